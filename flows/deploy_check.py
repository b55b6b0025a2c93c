"""``python -m castex_flows.deploy_check VAR...``: refuse a ``prefect deploy`` whose variables are unset.

prefect.yaml templates ``{{ $CASTEX_HOME }}`` and friends once, at deploy time; an
unset variable would leave ``''`` or the literal template in the deployment. Its
``build`` step runs this first: exit 2 with ``error: <VAR>: not set; …`` (the
message ``prefect deploy`` shows) unless every named variable is set and non-empty.
"""

from __future__ import annotations

import os
import sys

WHAT = {
    "CASTEX_HOME": "the castex checkout on the worker's machine",
    "CASTEX_MANIFEST": "the nightly library's manifest (CSV/JSON/YAML)",
    "CASTEX_LIBRARY_OUT": "the nightly library's output folder",
    "CASTEX_GIT_URL": "the git repository the worker clones (prefect.git.yaml)",
}


def missing(names: list[str], env: dict[str, str] | None = None) -> list[str]:
    env = os.environ if env is None else env
    return [n for n in names if not env.get(n, "").strip()]


def main(argv: list[str]) -> int:
    gone = missing(argv)
    for name in gone:
        print(f"error: {name}: not set ({WHAT.get(name, 'needed by prefect.yaml')}); export it before "
              "`prefect deploy` (see docs/prefect.md)", file=sys.stderr)
    return 2 if gone else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
