"""Render the converged Mitsuba 3 references that tests/test_render_mitsuba.py compares castex with,
into tests/data/mitsuba_refs.npz (float32, no pickle).

Every scene of tests/mitsuba_scenes.py (material × light) is rendered twice with independent
seeds at ``--spp`` samples per pixel each; the test uses their mean (2·spp in all) and the
difference of the halves gives the mean's noise floor (:func:`noise_floor_db`), which the test
checks sits ≥ 6 dB above each threshold. Needs Mitsuba 3 (``llvm_ad_rgb``) and Debian's
libllvm19 (scripts/setup.sh). On the 2-core dev box: about 1 min per 1024 spp per scene.

    python bench/mitsuba_refs.py                 # all scenes, 4096 spp per half
    python bench/mitsuba_refs.py --only metal_0.6/venice --spp 1024 --out /tmp/refs.npz
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from mitsuba_scenes import CAMS, ENVMAPS, MATERIALS, REFS, envmap_emitter, load_refs, mitsuba_render, noise_floor_db, write_ply  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spp", type=int, default=4096, help="samples per pixel of each of the two halves")
    ap.add_argument("--only", default="", help="comma-separated <material>/<light> keys (default: all)")
    ap.add_argument("--out", type=Path, default=REFS, help="npz to write; existing keys not re-rendered are kept")
    args = ap.parse_args(argv)

    from castex.camera import orbit_cameras
    from castex.doctor import find_libllvm19

    lib = find_libllvm19()
    if lib is None:
        print("error: libLLVM 19 not found; run `bash scripts/setup.sh`", file=sys.stderr)
        return 2
    os.environ["DRJIT_LIBLLVM_PATH"] = lib
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    from conftest import make_uv_sphere

    keys = [f"{m}/{e}" for m in MATERIALS for e in ENVMAPS]
    if args.only:
        keys = [k for k in keys if k in args.only.split(",")]
    out = load_refs(args.out) if args.out.is_file() else {}
    if out and int(out.get("spp", args.spp)) != args.spp:
        out = {}  # one spp for the whole file
    cams = orbit_cameras(**CAMS)
    with tempfile.TemporaryDirectory() as tmp:
        ply = write_ply(make_uv_sphere(), Path(tmp) / "sphere.ply")
        for key in keys:
            mat, env = key.split("/")
            t0 = time.perf_counter()
            halves = [mitsuba_render(mi, ply, MATERIALS[mat][0], cams, envmap_emitter(ENVMAPS[env]), spp=args.spp,
                                     seed=1000 * s) for s in range(2)]
            out[key] = np.stack(halves).astype(np.float32)
            print(f"{key:<20} {args.spp} spp ×2: noise floor {noise_floor_db(out[key]):.1f} dB "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    out["spp"] = np.array(args.spp)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = args.out.with_suffix(".tmp.npz")
    np.savez_compressed(tmp_path, **out)
    os.replace(tmp_path, args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
