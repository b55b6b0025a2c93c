"""castex.startup_gc: the CLI pauses the cyclic collector only for texture/refine/batch, and castex.api._flows
turns it back on (objects made so far frozen) before any flow runs.

Fails if another command would run with the collector off for its whole life (nothing else resumes it), if
``_flows`` stopped resuming (a whole texture run without cyclic collection), or if resume turned on a collector
the CLI never paused (a library user's own ``gc.disable()``)."""

from __future__ import annotations

import gc
import types

from castex import api, startup_gc


def test_pause_only_for_the_flow_commands_and_flows_resumes(monkeypatch, tmp_path):
    assert gc.isenabled()
    frozen = gc.get_freeze_count()
    try:
        for argv in ([], ["--version"], ["config", "show", "--preset", "paper"], ["render", "m.obj"], ["doctor"],
                     ["qa", "run"], ["--debug", "export", "x"]):
            assert not startup_gc.pause_for(argv) and gc.isenabled(), argv
        startup_gc.resume()  # nothing paused: nothing frozen
        assert gc.isenabled() and gc.get_freeze_count() == frozen
        gc.disable()  # a library user's own choice: resume (never paused) leaves it
        startup_gc.resume()
        assert not gc.isenabled()
        gc.enable()

        for argv in (["texture", "m.obj", "a cow", "-o", "out"], ["--verbose", "refine", "m.obj"], ["batch", "a.csv"]):
            assert startup_gc.pause_for(argv) and not gc.isenabled(), argv
            startup_gc.resume()
            assert gc.isenabled() and gc.get_freeze_count() >= frozen
            gc.unfreeze()

        # castex.api._flows resumes after its imports (the flows package stubbed: no Prefect import here)
        flows = types.SimpleNamespace(configure=lambda *a, **k: None)
        monkeypatch.setattr(api, "importlib", types.SimpleNamespace(import_module=lambda name: flows))
        monkeypatch.setattr(api, "quiet_prefect_user_errors", lambda: None)
        assert startup_gc.pause_for(["texture", "m.obj"]) and not gc.isenabled()
        assert api._flows(tmp_path) is flows
        assert gc.isenabled() and gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
        gc.enable()
