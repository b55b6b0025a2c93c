"""The caches that cut every castex process's fixed cost (issue #26 item 8) give exactly what they replace.

Known answers: a loss curve taken from its record is the dict and the PNG bytes that drawing it gives; a
changed history, an edited or replaced PNG is drawn again; code versions and package versions read back
from the machine cache equal those computed from scratch (a parse with ``ast``, ``importlib.metadata``).
"""

from __future__ import annotations

from importlib import metadata

import pytest

from castex import cache
from castex.errors import InputError
from castex.export import loss_plot

DRAW = loss_plot.plot_loss_curve  # drawing itself (the test counts the calls the cached path makes)
HISTORY = [{"step": i, "loss": 100.0 / (i + 1) + (i % 3)} for i in range(70)] + [{"step": 70, "loss": float("nan")}]


def _fresh(tmp_path, history, title):
    again = tmp_path / "again.png"
    return DRAW(history, again, title=title), again.read_bytes()


def test_a_recorded_loss_curve_is_what_drawing_it_gives_and_changes_are_drawn_again(tmp_path, monkeypatch):
    png, record = tmp_path / "run" / "loss.png", tmp_path / "run" / ".castex" / "loss.json"
    drawn, want = _fresh(tmp_path, HISTORY, "stage_1: loss per step")
    first = loss_plot.plot_loss_curve_once(HISTORY, png, record, title="stage_1: loss per step")
    assert first == drawn and png.read_bytes() == want and record.is_file()
    stamp = png.stat().st_mtime_ns

    calls = []
    real = loss_plot.plot_loss_curve
    monkeypatch.setattr(loss_plot, "plot_loss_curve", lambda *a, **k: calls.append(1) or real(*a, **k))
    second = loss_plot.plot_loss_curve_once(HISTORY, png, record, title="stage_1: loss per step")
    assert second == drawn and calls == [] and png.stat().st_mtime_ns == stamp  # not drawn, not rewritten

    longer = HISTORY + [{"step": 71, "loss": 0.5}]
    assert loss_plot.plot_loss_curve_once(longer, png, record, title="stage_1: loss per step") == \
        _fresh(tmp_path, longer, "stage_1: loss per step")[0] and calls == [1]
    assert loss_plot.plot_loss_curve_once(longer, png, record, title="other") == \
        _fresh(tmp_path, longer, "other")[0] and calls == [1, 1]  # the title is part of the drawing

    png.write_bytes(b"edited")  # an edited curve is drawn again, byte for byte
    assert loss_plot.plot_loss_curve_once(longer, png, record, title="other") is not None and calls == [1, 1, 1]
    assert png.read_bytes() == _fresh(tmp_path, longer, "other")[1]
    target = tmp_path / "elsewhere.png"  # a link in its place, even to the same bytes, is refused as drawing does
    target.write_bytes(png.read_bytes())
    png.unlink()
    png.symlink_to(target)
    with pytest.raises(InputError, match="symlink"):
        loss_plot.plot_loss_curve_once(longer, png, record, title="other")
    assert calls == [1, 1, 1, 1] and target.read_bytes() == _fresh(tmp_path, longer, "other")[1]
    png.unlink()
    loss_plot.plot_loss_curve_once(longer, png, record, title="other")
    assert calls == [1, 1, 1, 1, 1] and png.is_file() and not png.is_symlink()

    record.write_bytes(b"\x80\x04not json")  # a record castex did not write means "draw"
    loss_plot.plot_loss_curve_once(longer, png, record, title="other")
    assert calls == [1, 1, 1, 1, 1, 1]
    # no finite loss: nothing drawn, nothing written (what plot_loss_curve returns for it)
    assert loss_plot.plot_loss_curve_once([{"step": 0, "loss": float("inf")}], tmp_path / "none.png",
                                          tmp_path / "none.json", title="x") is None
    assert not (tmp_path / "none.png").exists() and not (tmp_path / "none.json").exists()


@pytest.mark.parametrize("roots", [("castex.stages",), ("castex_flows.texture_asset",), ("castex.guidance",)])
def test_code_versions_from_the_machine_cache_equal_a_fresh_parse(tmp_path, monkeypatch, roots):
    monkeypatch.setenv("CASTEX_CACHE", str(tmp_path / "cache"))

    def fresh():
        for fn in (cache._parsed_imports, cache.module_closure, cache.code_version, cache._distributions, cache._version):
            fn.cache_clear()
        return cache.module_closure(roots), cache.code_version(roots)

    first = fresh()  # parsed (and written to the cache)
    entries = list((tmp_path / "cache" / cache.IMPORTS_KIND).glob("*.json"))
    assert len(entries) >= len(first[0][0]) - 1  # one per module (a shared __init__ may be identical)
    second = fresh()  # read back
    assert second == first
    for entry in entries:  # entries that are not what castex wrote are parsed again, with the same answer
        entry.write_text('{"not": "a list"}')
    assert fresh() == first


def test_package_versions_from_the_machine_cache_equal_importlib_metadata(tmp_path, monkeypatch):
    monkeypatch.setenv("CASTEX_CACHE", str(tmp_path / "cache"))
    names = ["torch", "numpy", "trimesh", "prefect", "yaml", "PIL", "no_such_module_here"]
    want = {}
    for name in names:
        for dist in metadata.packages_distributions().get(name, []):
            want[dist] = metadata.version(dist)
    for _ in range(2):  # computed and written, then read back
        cache._distributions.cache_clear()
        cache._version.cache_clear()
        assert cache.package_versions(names) == dict(sorted(want.items()))
    assert len(list((tmp_path / "cache" / cache.DISTRIBUTIONS_KIND).glob("*.json"))) == 1
    # a distribution installed on sys.path is another key, and is found; so is its upgrade
    site = tmp_path / "site"
    info = site / "castex_fake_dist-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: castex-fake-dist\nVersion: 1.0\n")
    (info / "top_level.txt").write_text("castex_fake_top\n")
    monkeypatch.syspath_prepend(str(site))
    for version in ("1.0", "1.1"):
        if version == "1.1":  # what pip does: the old .dist-info goes, the new one comes
            info = info.rename(site / "castex_fake_dist-1.1.dist-info")
            (info / "METADATA").write_text("Metadata-Version: 2.1\nName: castex-fake-dist\nVersion: 1.1\n")
        cache._distributions.cache_clear()
        cache._version.cache_clear()
        assert cache.package_versions(["castex_fake_top"]) == {"castex-fake-dist": version}
    assert len(list((tmp_path / "cache" / cache.DISTRIBUTIONS_KIND).glob("*.json"))) == 3
