"""A plugin defined in a script or notebook (module ``__main__``, which has no ``__spec__``).

Known answers: the cache key of a script-defined stage follows its source text
(``inspect.getsource``) — the same source gives the same key, an edited one another —
and a plugin without any source (``exec`` of a string) is refused with one line.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

from prefect_helpers import REPO, base_env

SCRIPT = '''
import sys
from castex import plugins
from castex.config import load_config
from castex.stages import dag

@plugins.register("stage", "preprocess.mine")
def mine(inputs, cfg, out_dir, params):
    return {{"mesh": inputs["mesh"]}}  # {marker}

cfg = load_config("smoke", ["mesh.impl=mine"])
nodes = dag.plan("texture_asset", cfg, {{"prompt": "a cow"}}, {{"mesh": sys.argv[1]}})
print("KEY", next(n.key for n in nodes if n.stage.name == "preprocess"))
'''


def _run(tmp_path, body: str, mesh) -> subprocess.CompletedProcess:
    script = tmp_path / "my_script.py"
    script.write_text(body)
    return subprocess.run([sys.executable, str(script), str(mesh)], capture_output=True, text=True, timeout=120,
                          env=base_env(), cwd=REPO)


def test_a_plugin_defined_in_a_script_is_keyed_by_its_source(tmp_path, spot_obj):
    first = _run(tmp_path, SCRIPT.format(marker="v1"), spot_obj)
    assert first.returncode == 0, first.stderr[-2000:]
    again = _run(tmp_path, SCRIPT.format(marker="v1"), spot_obj)
    edited = _run(tmp_path, SCRIPT.format(marker="v2"), spot_obj)
    keys = [p.stdout.split("KEY ")[1].strip() for p in (first, again, edited)]
    assert keys[0] == keys[1] != keys[2], keys


def test_a_plugin_without_source_is_refused_in_one_line(tmp_path, spot_obj):
    body = SCRIPT.format(marker="v1").replace(
        '@plugins.register("stage", "preprocess.mine")\ndef mine(inputs, cfg, out_dir, params):\n'
        '    return {"mesh": inputs["mesh"]}  # v1\n',
        textwrap.dedent('''
        ns = {}
        exec("def mine(inputs, cfg, out_dir, params):\\n    return {'mesh': inputs['mesh']}\\n", ns)
        plugins.register("stage", "preprocess.mine", ns["mine"])
        from castex.errors import CastexError
        try:
            dag.plan("texture_asset", load_config("smoke", ["mesh.impl=mine"]), {"prompt": "a cow"}, {"mesh": sys.argv[1]})
        except CastexError as exc:
            print("REFUSED", exc.what, "|", exc.hint)
            raise SystemExit(0)
        '''))
    assert "exec(" in body
    proc = _run(tmp_path, body, spot_obj)
    assert proc.returncode == 0, proc.stderr[-2000:]
    line = proc.stdout.split("REFUSED ", 1)[1].strip()
    assert "\n" not in line and "keeps no source" in line and "define it in a .py file" in line, line
