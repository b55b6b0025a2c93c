"""castex_flows.tasks pieces that need no Prefect server: cache keys and the OOM fallback."""

from __future__ import annotations

import logging
import pytest
import torch

from castex.config import load_config
from castex_flows import tasks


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


def test_stage_task_persists_nothing_prefect_could_unpickle():
    """Prefect picks a result file's deserializer from the file: the stage task keeps results in memory."""
    assert tasks.run_stage.persist_result is False
    assert tasks.run_stage.result_serializer == "json"
    assert tasks.run_stage.task_run_name == "{stage} · {asset_id}"
