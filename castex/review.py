"""The review loop of a library (issue #22): decisions next to the manifest, reruns of the rejects,
and the small local server ``castex review LIBRARY_DIR`` that the library's ``index.html`` posts to.

Decisions live in ``<manifest folder>/<manifest stem>.review.json``::

    {"manifest": "assets.csv", "decisions": {"<asset id>": {"decision": "approved" | "rejected" | "pending",
        "note": "...", "prompt": "<new prompt or empty>", "decided_at": "<UTC ISO>", "reruns": 2,
        "applied": {"prompt": "...", "seed": 3}}}}

``castex batch MANIFEST --rerun rejected`` re-textures exactly the rejected rows — with the new prompt
when the reviewer gave one, else with the next seed (the row's seed + its rerun count) — answers every
undecided row from the cache, and does not touch approved rows at all (their earlier result row is
kept). A rerun row goes back to ``pending`` with what was applied recorded, and every later batch of
that manifest applies it too (so the new result stays cached).
"""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from .errors import InputError
from .io import loads_json, read_json, write_json_atomic

DECISIONS = ("approved", "rejected", "pending")
MAX_TEXT = 2000
RERUN_CHOICES = ("rejected",)


def decisions_path(manifest: str | Path) -> Path:
    manifest = Path(manifest).resolve()
    return manifest.with_name(f"{manifest.stem}.review.json")


def read_decisions(manifest: str | Path) -> dict[str, dict[str, Any]]:
    """``{asset id: decision record}`` (empty without a file); a file that is not ours is refused."""
    path = decisions_path(manifest)
    if not path.exists():
        return {}
    if path.is_symlink() or not path.is_file():
        raise InputError("review decisions file is not a regular file", path=path, hint="remove it")
    try:
        doc = read_json(path)
        decisions = doc["decisions"]
        if not isinstance(decisions, dict):
            raise TypeError("decisions is not an object")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"not a castex review file ({exc})", path=path,
                         hint="fix or delete it; `castex review LIBRARY_DIR` writes a new one") from exc
    return {str(k): v for k, v in decisions.items() if isinstance(v, dict)}


def write_decisions(manifest: str | Path, decisions: dict[str, dict[str, Any]]) -> Path:
    return write_json_atomic(decisions_path(manifest), {"manifest": Path(manifest).name, "decisions": decisions})


def validate_decision(body: Any, known_ids: set[str]) -> tuple[str, dict[str, Any]]:
    """A posted decision ``{"id", "decision", "note"?, "prompt"?}`` → (id, record); InputError otherwise."""
    if not isinstance(body, dict):
        raise InputError("decision must be a JSON object")
    asset_id, decision = body.get("id"), body.get("decision")
    if not isinstance(asset_id, str) or asset_id not in known_ids:
        raise InputError(f"unknown asset id {str(asset_id)[:80]!r}")
    if decision not in DECISIONS:
        raise InputError(f"decision must be one of {', '.join(DECISIONS)}")
    note, prompt = body.get("note") or "", body.get("prompt") or ""
    if not isinstance(note, str) or not isinstance(prompt, str) or len(note) > MAX_TEXT or len(prompt) > MAX_TEXT:
        raise InputError(f"note and prompt must be strings of at most {MAX_TEXT} characters")
    return asset_id, {"decision": decision, "note": note.strip(), "prompt": " ".join(prompt.split()),
                      "decided_at": datetime.now(timezone.utc).isoformat(timespec="seconds")}


def record_decision(manifest: str | Path, asset_id: str, record: dict[str, Any]) -> dict[str, Any]:
    """Store one decision (keeping the row's rerun count and what earlier reruns applied)."""
    decisions = read_decisions(manifest)
    old = decisions.get(asset_id, {})
    decisions[asset_id] = {**record, "reruns": int(old.get("reruns", 0)), "applied": old.get("applied") or {}}
    write_decisions(manifest, decisions)
    return decisions[asset_id]


def apply_decisions(assets: list[dict[str, Any]], decisions: dict[str, dict[str, Any]], rerun: str | None,
                    base_seed) -> tuple[list[dict[str, Any]], list[str], set[str]]:
    """The rows to run for a batch: → (assets with earlier reruns' prompt/seed applied and, with
    ``rerun="rejected"``, the rejected ones changed; ids rerun now; ids to leave untouched (approved)).

    ``base_seed(asset) -> int`` gives a row's configured seed (preset + overrides).
    """
    if rerun is not None and rerun not in RERUN_CHOICES:
        raise InputError(f"--rerun {rerun!r}: unknown", hint=f"use --rerun {' or '.join(RERUN_CHOICES)}")
    out, rerun_ids, skip = [], [], set()
    for asset in assets:
        rec = decisions.get(asset["id"], {})
        asset = dict(asset, overrides=list(asset["overrides"]))
        applied = dict(rec.get("applied") or {})
        if rerun and rec.get("decision") == "approved":
            skip.add(asset["id"])
        elif rerun and rec.get("decision") == "rejected":
            if rec.get("prompt"):
                applied["prompt"] = rec["prompt"]
            else:
                applied["seed"] = int(applied.get("seed", base_seed(asset))) + 1
            rerun_ids.append(asset["id"])
            asset["applied"] = applied
        if applied.get("prompt"):
            asset["prompt"] = applied["prompt"]
        if "seed" in applied:
            asset["overrides"].append(f"seed={int(applied['seed'])}")
        out.append(asset)
    return out, rerun_ids, skip


def mark_rerun(manifest: str | Path, assets: list[dict[str, Any]], rerun_ids: list[str]) -> None:
    """After a rerun: those rows go back to ``pending`` with what was applied (the next review decides)."""
    decisions = read_decisions(manifest)
    for asset in assets:
        if asset["id"] in rerun_ids:
            rec = decisions.get(asset["id"], {})
            decisions[asset["id"]] = {**rec, "decision": "pending", "reruns": int(rec.get("reruns", 0)) + 1,
                                      "applied": asset.get("applied") or {},
                                      "rerun_at": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    write_decisions(manifest, decisions)


# --- the local server --------------------------------------------------------------------------------
def library_manifest(library_dir: Path) -> tuple[Path, set[str]]:
    """The manifest a library was made from and its asset ids (from ``library.json``)."""
    path = Path(library_dir) / "library.json"
    if not path.is_file() or path.is_symlink():
        raise InputError("not a castex library (library.json missing)", path=library_dir,
                         hint="pass the -o folder of a `castex batch` run")
    try:
        doc = read_json(path)
        return Path(doc["manifest"]), {str(a["id"]) for a in doc["assets"]}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"library.json is not castex's ({exc})", path=path) from exc


def make_server(library_dir: str | Path, port: int = 0, host: str = "127.0.0.1"):
    """A ThreadingHTTPServer on ``host:port`` (0 = any free port) that serves the library's files
    (regular files inside it only, never through a symlink) and ``GET/POST /api/decisions``."""
    from http import HTTPStatus
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
    import mimetypes

    root = Path(library_dir).resolve()
    manifest, ids = library_manifest(root)

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, fmt, *args):  # quiet: the terminal shows decisions, not every request
            pass

        def _send(self, code: int, body: bytes, ctype: str = "application/json") -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):  # noqa: N802
            from urllib.parse import unquote, urlsplit

            path = unquote(urlsplit(self.path).path)
            if path == "/api/decisions":
                return self._send(200, json.dumps(read_decisions(manifest)).encode())
            rel = path.lstrip("/") or "index.html"
            target = root / rel
            try:
                parts_ok = not any(p in ("..", "") for p in Path(rel).parts)
                inside = target.resolve().is_relative_to(root)
                links = any((root / Path(*Path(rel).parts[:i + 1])).is_symlink() for i in range(len(Path(rel).parts)))
            except (OSError, ValueError):
                parts_ok = inside = False
                links = True
            if not (parts_ok and inside and not links and target.is_file()):
                return self._send(404, b"not found", "text/plain")
            ctype = mimetypes.guess_type(target.name)[0] or "application/octet-stream"
            self._send(200, target.read_bytes(), ctype)

        def do_POST(self):  # noqa: N802
            if self.path != "/api/decisions":
                return self._send(404, b"not found", "text/plain")
            length = int(self.headers.get("Content-Length") or 0)
            if length > 16384:
                return self._send(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, b'{"error": "too large"}')
            try:
                asset_id, record = validate_decision(loads_json(self.rfile.read(length) or b"null"), ids)
                saved = record_decision(manifest, asset_id, record)
            except (InputError, ValueError) as exc:
                return self._send(400, json.dumps({"error": str(exc)}).encode())
            print(f"{asset_id}: {saved['decision']}" + (f" ({saved['note']})" if saved["note"] else ""), flush=True)
            self._send(200, json.dumps({"id": asset_id, **saved}).encode())

    return ThreadingHTTPServer((host, port), Handler)
