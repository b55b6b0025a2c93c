"""Source checkouts only: the import name ``castex_flows`` is the top-level ``flows/`` folder.

Installed castex (wheel or ``pip install -e .``) maps ``castex_flows`` to ``flows/``
itself (pyproject ``[tool.setuptools.package-dir]``), so this file is not part of
any distribution; it only lets ``PYTHONPATH=<checkout>`` import the same code.
"""

from pathlib import Path

__path__ = [str(Path(__file__).resolve().parent.parent / "flows")]
exec(compile((Path(__path__[0]) / "__init__.py").read_text(encoding="utf-8"), __path__[0] + "/__init__.py", "exec"))
