"""Which Prefect castex talks to: whatever Prefect's own settings name, else one embedded home per user.

Prefect decides (:func:`prefect.settings.get_current_settings`), from every source it reads:
the environment, ``./.env``, ``./prefect.toml``, ``./pyproject.toml [tool.prefect]`` and the
active profile of ``profiles.toml`` (``prefect config set`` / ``prefect profile use``):

1. Those settings name an API (``api.url``): runs go there (a Prefect server, or Prefect
   Cloud when the URL is ``api.prefect.cloud``), and Prefect's own result settings apply;
   castex keeps only its own stage results in the run folder.
2. They name none — Prefect itself would start an ephemeral server: castex starts its
   *embedded* one instead (castex_flows.server: it survives a Ctrl-C long enough to write
   the checkpoint), with one Prefect home per user, ``$CASTEX_PREFECT_HOME`` or
   ``castex.io.cache_root()/prefect`` (``~/.cache/castex/prefect``). A ``PREFECT_HOME`` the
   user exported themselves is respected as that home.

:func:`prefect_mode` reports the decision (``castex doctor`` prints it).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from castex.io import cache_root
from castex_flows.server import start_embedded_server
from castex.log import configure_logging

CLOUD_HOST = "api.prefect.cloud"
HOME_ENV = "CASTEX_PREFECT_HOME"
# Defaults only: a value the user exports wins (os.environ.setdefault).
DEFAULTS = {
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "300",  # as castex's own (castex_flows.server)
    "PREFECT_RESULTS_PERSIST_BY_DEFAULT": "true",
    # castex's stdlib loggers also go to the API (run logs in the UI); flows attach it themselves too (castex_flows.runs.ensure_castex_logs)
    "PREFECT_LOGGING_EXTRA_LOGGERS": "castex",
    "PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW": "ignore",
}
# A compact terminal: Prefect's and Dask's INFO lines go to the API / nowhere, not the console.
QUIET = {
    "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL": "WARNING",
    "DASK_LOGGING__DISTRIBUTED": "warning",
    "DASK_DISTRIBUTED__LOGGING__DISTRIBUTED": "warning",
}


def prefect_settings():
    """Prefect's settings as Prefect resolves them *now* (a fresh read of every source, not the copy
    Prefect froze when it was imported)."""
    from prefect.settings import Settings

    return Settings()


def _sources_may_name_api(cwd: Path | None = None) -> bool:
    """False only when none of the sources Prefect reads could name an API: no ``PREFECT_PROFILE`` /
    ``PREFECT_PROFILES_PATH`` in the environment, no ``./.env`` with a ``PREFECT_`` line, no
    ``./prefect.toml``, no ``[tool.prefect]`` in ``./pyproject.toml``, and no user ``profiles.toml``
    (Prefect's built-in profiles are used then, whose default, ``ephemeral``, names none). Then the answer
    is known without importing Prefect (~2.2 s CPU: ``castex doctor`` asks on every call); in every other
    case Prefect itself is asked, so its own resolution still decides."""
    import tomllib

    cwd = Path.cwd() if cwd is None else cwd
    if os.environ.get("PREFECT_PROFILE") or os.environ.get("PREFECT_PROFILES_PATH") or (cwd / "prefect.toml").exists():
        return True
    home = Path(os.environ.get("PREFECT_HOME") or Path.home() / ".prefect").expanduser()
    if (home / "profiles.toml").exists():
        return True
    try:
        if (cwd / ".env").exists() and "PREFECT_" in (cwd / ".env").read_text(encoding="utf-8", errors="replace"):
            return True
        if (cwd / "pyproject.toml").exists():
            return "prefect" in tomllib.loads((cwd / "pyproject.toml").read_text(encoding="utf-8")).get("tool", {})
    except (OSError, tomllib.TOMLDecodeError, AttributeError):
        return True  # unreadable here: let Prefect say what it makes of it
    return False


def configured_api() -> tuple[str | None, str]:
    """``(api_url, where it came from)`` from Prefect's own settings, or ``(None, "")``."""
    if os.environ.get("PREFECT_API_URL"):  # the environment wins over every other source (Prefect's order)
        return os.environ["PREFECT_API_URL"], "environment (PREFECT_API_URL)"
    if not _sources_may_name_api():
        return None, ""
    settings = prefect_settings()
    url = settings.api.url
    if not url:
        return None, ""
    if os.environ.get("PREFECT_API_URL"):
        return str(url), "environment (PREFECT_API_URL)"
    import tomllib

    try:  # only to name it in the message: Prefect has already resolved the URL
        active = tomllib.loads(Path(settings.profiles_path).read_text(encoding="utf-8")).get("active")
    except (OSError, tomllib.TOMLDecodeError):
        active = None
    profile = os.environ.get("PREFECT_PROFILE") or active or "ephemeral"
    return str(url), f"Prefect settings (.env, prefect.toml, pyproject.toml [tool.prefect] or profile {profile!r})"


def embedded_home(env: dict[str, str] | None = None) -> Path:
    """The one embedded Prefect home of this user (``$CASTEX_PREFECT_HOME`` or ``cache_root()/prefect``)."""
    env = os.environ if env is None else env
    if env.get(HOME_ENV):
        return Path(env[HOME_ENV]).expanduser()
    if env.get("PREFECT_HOME"):
        return Path(env["PREFECT_HOME"]).expanduser()
    return cache_root() / "prefect"


def prefect_mode() -> dict[str, Any]:
    """Which Prefect runs go to: ``{"mode": "embedded" | "server" | "cloud", "api_url", "source", "home"}``."""
    url, source = configured_api()
    if url:
        mode = "cloud" if CLOUD_HOST in url else "server"
        return {"mode": mode, "api_url": url, "source": source, "home": None}
    return {"mode": "embedded", "api_url": None, "source": "nothing configured: castex's embedded server",
            "home": str(embedded_home())}


def start_embedded(home: Path) -> str:
    """Start castex's own embedded Prefect server on ``home`` and return its API URL.

    Not Prefect's ephemeral child process: that one sits in castex's process group
    and dies first on Ctrl-C. :mod:`castex_flows.server` runs it in its own session with
    a parent-death signal, so it outlives a Ctrl-C long enough for castex to
    write its checkpoint and manifest, and never outlives castex.
    """
    return start_embedded_server(home)


def configure(root: str | Path | None = None, *, verbose: bool = False) -> dict[str, Any]:
    """Set Prefect's environment for this process (and the workers it spawns); returns :func:`prefect_mode`.

    Call it before ``import prefect``: castex's defaults (DEFAULTS) are read when Prefect is imported. ``root``
    (a run or library folder) is created; castex's stage results live under it
    whatever the mode. ``verbose``: DEBUG castex logs and Prefect/Dask INFO on
    the terminal.
    """
    if root is not None:
        Path(root).resolve().mkdir(parents=True, exist_ok=True)
    for key, value in DEFAULTS.items():
        os.environ.setdefault(key, value)
    if not verbose:
        for key, value in QUIET.items():
            os.environ.setdefault(key, value)
    mode = prefect_mode()
    if mode["mode"] == "embedded":
        home = Path(mode["home"])
        home.mkdir(parents=True, exist_ok=True)
        os.environ["PREFECT_HOME"] = str(home)
        url = start_embedded(home)
        os.environ["PREFECT_API_URL"] = url  # for this process's children (workers) as well
        _reload_prefect_settings()
        mode["api_url"] = url
    configure_logging(verbose=verbose)
    return mode


def _reload_prefect_settings() -> None:
    """Make this process's Prefect use the embedded server: Prefect built its root settings context
    when it was imported (before the server existed); rebuild it the way its import does."""
    import prefect.context

    prefect.context.GLOBAL_SETTINGS_CONTEXT = prefect.context.root_settings_context()
