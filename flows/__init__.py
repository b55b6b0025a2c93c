"""Prefect flows wrapping :mod:`castex.stages` — the only place castex imports Prefect.

Call :func:`castex_flows.env.configure` *before* importing the flow modules: Prefect
reads PREFECT_HOME and friends when it is first imported.
"""
