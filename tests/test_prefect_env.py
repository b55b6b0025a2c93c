"""Which Prefect castex uses, run names and artifact keys, and the rate of progress log lines.

Known answers: Prefect's own settings sources (environment, ./.env, ./prefect.toml,
./pyproject.toml [tool.prefect], the active profile of profiles.toml) — castex must
follow each of them, because it asks Prefect — and its artifact-key alphabet
(lowercase letters, digits, dashes).
"""

from __future__ import annotations

import logging
from datetime import datetime, timezone
from pathlib import Path

import pytest

from castex_flows.env import embedded_home, prefect_mode
from castex_flows.runs import artifact_key, asset_run_name, library_run_name, stage_run_name

URL = "http://127.0.0.1:4200/api"


@pytest.fixture
def user(tmp_path, monkeypatch):
    """A user folder with no Prefect setting anywhere: its own Prefect home, the cwd an empty project."""
    for key in ("PREFECT_API_URL", "PREFECT_PROFILE", "PREFECT_PROFILES_PATH"):
        monkeypatch.delenv(key, raising=False)
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("PREFECT_HOME", str(home))
    project = tmp_path / "project"
    project.mkdir()
    monkeypatch.chdir(project)
    return home, project


@pytest.mark.parametrize("source", ["env", ".env", "prefect.toml", "pyproject", "profile"])
def test_every_prefect_settings_source_names_the_server(user, monkeypatch, source):
    home, project = user
    assert prefect_mode()["mode"] == "embedded"  # nothing configured yet
    if source == "env":
        monkeypatch.setenv("PREFECT_API_URL", URL)
    elif source == ".env":
        (project / ".env").write_text(f"PREFECT_API_URL={URL}\n")
    elif source == "prefect.toml":
        (project / "prefect.toml").write_text(f'[api]\nurl = "{URL}"\n')
    elif source == "pyproject":
        (project / "pyproject.toml").write_text(f'[project]\nname = "mine"\n\n[tool.prefect.api]\nurl = "{URL}"\n')
    else:
        (home / "profiles.toml").write_text(f'active = "mine"\n\n[profiles.mine]\nPREFECT_API_URL = "{URL}"\n')
    mode = prefect_mode()
    assert mode["mode"] == "server" and mode["api_url"] == URL and mode["home"] is None, mode
    if source == "profile":
        assert "'mine'" in mode["source"]


def test_the_environment_beats_the_profile_and_cloud_is_named(user, monkeypatch):
    home, project = user
    (home / "profiles.toml").write_text(
        'active = "c"\n\n[profiles.c]\nPREFECT_API_URL = "https://api.prefect.cloud/api/accounts/a/workspaces/w"\n')
    assert prefect_mode()["mode"] == "cloud"
    monkeypatch.setenv("PREFECT_API_URL", URL)
    assert prefect_mode()["api_url"] == URL and prefect_mode()["source"] == "environment (PREFECT_API_URL)"


def test_nothing_configured_is_one_embedded_home_per_user(user, tmp_path, monkeypatch):
    monkeypatch.delenv("PREFECT_HOME")
    monkeypatch.setenv("CASTEX_CACHE", str(tmp_path / "cache"))
    mode = prefect_mode()
    assert mode == {"mode": "embedded", "api_url": None, "source": mode["source"],
                    "home": str(tmp_path / "cache" / "prefect")}
    assert embedded_home({"CASTEX_PREFECT_HOME": str(tmp_path / "x")}) == tmp_path / "x"
    assert embedded_home({"PREFECT_HOME": str(tmp_path / "y")}) == tmp_path / "y"  # the user's own home is kept


def test_run_names_and_artifact_keys():
    assert asset_run_name("/runs/lib/spot", "a  cow\n") == "spot · a cow"
    assert stage_run_name("stage_1", "/runs/lib/spot") == "stage_1 · spot"
    assert library_run_name("/m/nightly.csv", datetime(2026, 12, 15, 2, 0, tzinfo=timezone.utc)) == \
        "nightly · 2026-12-15 02:00"
    assert artifact_key("Cow_Red.v2", "summary") == "castex-cow-red-v2-summary"
    assert artifact_key("__x__", "library") == "castex-x-library"


def test_progress_lines_every_ten_percent_or_thirty_seconds(caplog):
    from castex.log import ProgressLog

    now = [0.0]
    logger = logging.getLogger("castex.test")
    with caplog.at_level(logging.INFO, logger="castex.test"):
        progress = ProgressLog(logger, "stage_1", 500, clock=lambda: now[0])
        logged = []
        for step in range(1, 501):
            now[0] += 0.1  # 0.1 s a step: 50 steps (10 %) take 5 s, well under 30 s
            if progress.update(step, 0.5, 640):
                logged.append(step)
    assert logged == list(range(50, 501, 50))
    assert caplog.records[0].getMessage() == "stage_1 step 50/500 (10%) loss 0.5 t 640 ETA 0m45s"
    slow = ProgressLog(logger, "stage_2", 1000, clock=lambda: now[0])
    now[0] += 31.0  # one slow step: 30 s passed, log although only 0.1 % is done
    assert slow.update(1, 0.5) and not slow.update(2, 0.5)


def test_the_tests_prefect_clients_load_the_one_certificate_bundle(monkeypatch):
    """tests/conftest.py gives Prefect's clients a one-certificate CA bundle (PREFECT_API_SSL_CERT_FILE), as every
    test server is plain http on 127.0.0.1: known answer, the SSL context a Prefect client builds trusts exactly 1
    CA (certifi's bundle: > 100). Fails if Prefect stops reading the setting and the suite pays certifi's load again."""
    import ssl

    import certifi
    from prefect.client.orchestration import SyncPrefectClient

    made = []
    real = ssl.create_default_context
    monkeypatch.setattr(ssl, "create_default_context", lambda *a, **k: made.append(real(*a, **k)) or made[-1])
    assert ssl.create_default_context(cafile=certifi.where()).cert_store_stats()["x509_ca"] > 100
    made.clear()
    SyncPrefectClient("http://127.0.0.1:9/api")  # builds its httpx client; connects to nothing
    assert [ctx.cert_store_stats()["x509_ca"] for ctx in made] == [1]
