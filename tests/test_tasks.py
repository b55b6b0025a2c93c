"""flows.tasks pieces that need no Prefect server: cache keys and the OOM fallback."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import pytest
import torch

from castex.config import load_config
from flows import tasks


def test_cuda_oom_retries_with_half_the_views_and_says_so(caplog):
    seen = []

    def run(cfg):
        seen.append(cfg.stage_2.views_per_step)
        if cfg.stage_2.views_per_step > 2:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return {"maps": "ok"}

    with caplog.at_level(logging.WARNING, logger="castex.flows"):
        assert tasks._halving_views_on_oom(run, load_config("paper"), "stage_2") == {"maps": "ok"}
    assert seen == [8, 4, 2]
    assert "retrying with 4" in caplog.text and "retrying with 2" in caplog.text


def test_oom_with_one_view_is_not_hidden():
    def run(cfg):
        raise torch.OutOfMemoryError("CUDA out of memory")

    with pytest.raises(torch.OutOfMemoryError):
        tasks._halving_views_on_oom(run, load_config("paper", ["stage_1.views_per_step=1"]), "stage_1")


def test_cache_key_hashes_file_contents_and_only_the_named_config_sections(tmp_path):
    key_fn = tasks.content_cache_key(("mesh",), ("stage_2",))
    ctx = SimpleNamespace(task=SimpleNamespace(name="stage_2"))
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    a.write_bytes(b"same bytes")
    b.write_bytes(b"same bytes")
    cfg = load_config("smoke").model_dump(mode="json")
    key = lambda mesh, config, **kw: key_fn(ctx, {"mesh": str(mesh), "config": config, "out_dir": "/run", **kw})  # noqa: E731
    assert key(a, cfg) == key(b, cfg)  # contents, not path strings
    b.write_bytes(b"other bytes")
    assert key(a, cfg) != key(b, cfg)
    other_stage_1 = load_config("smoke", ["stage_1.steps=99"]).model_dump(mode="json")
    assert key(a, cfg) == key(a, other_stage_1)  # a stage-I setting does not touch stage II's key
    other_stage_2 = load_config("smoke", ["stage_2.lr=0.5"]).model_dump(mode="json")
    assert key(a, cfg) != key(a, other_stage_2)
    assert key(a, cfg, resume=False) == key(a, cfg, resume=True)  # --no-resume is refresh_cache, not a new key
