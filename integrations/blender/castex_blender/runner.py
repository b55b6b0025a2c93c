"""How the add-on runs castex: a ``castex`` subprocess or a Prefect deployment run (no bpy here).

Blender's Python never imports castex, torch or Prefect: this module only builds
``castex`` command lines, starts and watches the subprocess (its merged
stdout/stderr goes to ``castex.log`` in the job folder), reads castex's progress
lines (``stage_1 step 4/12 (33%) …``, :class:`castex.log.ProgressLog`) and its
one-line ``error: …`` message, and — in Prefect mode — talks to the Prefect REST
API with :mod:`urllib` (create a flow run of a deployment, poll its state and logs,
cancel it).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn

# what the maps to train are called in the panel → castex's names (`castex refine --train`, *.train_maps)
TRAIN_NAMES = {"albedo": "kd", "roughness": "roughness", "metallic": "metallic", "normal": "normal"}
# castex.log.ProgressLog's lines (Prefect logs) and tqdm's bar on the terminal (`stage_1:  33%|███ | 4/12 [...]`)
STEP_LINE = re.compile(r"\b(stage_[12])(?: step |:\s+\d+%\|[^|]*\|\s*)(\d+)/(\d+)")
RESUME_LINE = re.compile(r"\b(stage_[12]): resuming from checkpoint at step (\d+)/(\d+)")
STAGE_ORDER = ("load", "preprocess", "unwrap", "encode_prompt", "prepare_light", "stage_1", "import_asset",
               "stage_2", "export", "evaluate")


class JobError(Exception):
    """A refusal or failure to show as one Blender error report (``error: <what>: <why>; <what to do>``)."""


def environment() -> dict[str, str]:
    """The environment for castex: Blender's own Python settings removed (castex has its own Python)."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}


def find_castex(setting: str) -> list[str]:
    """The castex command: ``setting`` is a ``castex`` executable, a virtual environment folder holding
    ``bin/castex``, or empty (the ``castex`` on PATH). → argv prefix; :class:`JobError` when there is none."""
    setting = (setting or "").strip()
    if not setting:
        found = shutil.which("castex")
        if found is None:
            raise JobError("error: castex executable: no `castex` on PATH; install castex (pip install castex) or "
                           "set its path or virtual environment in the add-on preferences")
        return [found]
    path = Path(setting).expanduser()
    if path.is_dir():
        for candidate in (path / "bin" / "castex", path / "Scripts" / "castex.exe"):
            if candidate.is_file():
                return [str(candidate)]
        raise JobError(f"error: castex executable: {path} is a folder without bin/castex; point the add-on "
                       "preferences at castex's virtual environment or at the castex executable")
    if not path.is_file() or not os.access(path, os.X_OK):
        raise JobError(f"error: castex executable: {path} does not exist or is not executable; fix the path in "
                       "the add-on preferences (Edit > Preferences > Add-ons > castex)")
    return [str(path)]


def list_presets(castex: list[str], timeout: float = 60.0) -> list[str]:
    """The preset names castex knows (``castex config presets``: the preset registry)."""
    try:
        res = subprocess.run([*castex, "config", "presets"], capture_output=True, text=True, timeout=timeout,
                             env=environment())
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise JobError(f"error: castex executable: `{' '.join(castex)} config presets` did not run ({exc}); "
                       "check the add-on preferences") from None
    if res.returncode != 0:
        raise JobError(error_line(res.stdout + res.stderr) or f"error: castex config presets exited {res.returncode}")
    return [line.strip() for line in res.stdout.splitlines() if line.strip()]


# The export profiles whose files the add-on can put back into a Blender material: separate albedo, roughness,
# metallic and normal maps (castex_blender.apply.NEEDED). unreal/unity-* pack roughness and metallic into ORM /
# mask maps; a third-party profile may write anything.
APPLIED_PROFILES = ("gltf", "blender")


@dataclass(frozen=True)
class Settings:
    """What the panel asks castex for (one job)."""

    prompt: str
    preset: str = "smoke"
    mode: str = "texture"  # texture | refine
    texture_size: int = 0  # 0: the preset's
    seed: int = 0
    maps: tuple[str, ...] = ("albedo", "roughness", "metallic", "normal")
    export_profile: str = "gltf"
    overrides: tuple[str, ...] = ()  # extra --set KEY=VALUE (advanced; the tests shorten runs with them)

    def set_overrides(self) -> list[str]:
        """Every choice as castex config overrides (``--set`` strings, also the Prefect deployment's ``overrides``)."""
        trained = json.dumps([TRAIN_NAMES[m] for m in self.maps]).replace('"', "")
        out = ["unwrap.mode=keep", f"seed={self.seed}", f"export.profile={self.export_profile}"]
        if self.texture_size:
            out.append(f"texture.size={self.texture_size}")
            if self.mode == "refine":
                out.append("texture.resize_inputs=true")
        stages = ("stage_2",) if self.mode == "refine" else ("stage_1", "stage_2")
        out += [f"{stage}.train_maps={trained}" for stage in stages]
        return out + list(self.overrides)

    def cli_args(self, glb: Path, run_dir: Path) -> list[str]:
        """``castex texture|refine GLB PROMPT -o RUN --preset P --set …`` (after the castex executable)."""
        if not self.maps:
            raise JobError("error: maps to train: none chosen; tick at least one of albedo, roughness, metallic, normal")
        if self.export_profile not in APPLIED_PROFILES:  # refused before the run, not after it (apply.missing_maps)
            raise JobError(f"error: export profile {self.export_profile!r}: its packed map files cannot be put back "
                           f"into Blender materials; choose {' or '.join(APPLIED_PROFILES)} (for engine files run "
                           "castex export on the job's run folder afterwards)")
        args = [self.mode, str(glb), self.prompt, "-o", str(run_dir), "--preset", self.preset]
        for value in self.set_overrides():
            args += ["--set", value]
        return args

    def key(self, glb_sha256: str) -> str:
        """The job folder's name: the exported scene's content + every setting (same inputs → same folder,
        so castex's stage cache and checkpoints in it serve a second press and resume a cancelled run)."""
        doc = json.dumps({"glb": glb_sha256, "settings": self.__dict__}, sort_keys=True, default=list)
        return hashlib.sha256(doc.encode()).hexdigest()[:16]


def error_line(text: str) -> str | None:
    """castex's one-line message (the last ``error: …`` line of its output), if any."""
    hits = [line.strip() for line in text.splitlines() if line.strip().startswith("error:")]
    return hits[-1] if hits else None


@dataclass
class Progress:
    """What castex reported so far: the stage that is running, its step and total, and a resume."""

    stage: str = ""
    step: int = 0
    total: int = 0
    resumed: dict[str, int] = field(default_factory=dict)  # stage → the checkpoint step it resumed from
    first_step: dict[str, int] = field(default_factory=dict)  # stage → the first step it reported

    def feed(self, text: str) -> None:
        for line in re.split(r"[\r\n]+", text):  # tqdm redraws its bar with carriage returns
            m = RESUME_LINE.search(line)
            if m:
                self.resumed[m.group(1)] = int(m.group(2))
                self.stage, self.step, self.total = m.group(1), int(m.group(2)), int(m.group(3))
                continue
            m = STEP_LINE.search(line)
            if m:
                self.stage, self.step, self.total = m.group(1), int(m.group(2)), int(m.group(3))
                self.first_step.setdefault(self.stage, self.step)

    def fraction(self) -> float:
        """Overall progress in [0, 1]: stage I is the first half, stage II the second (their steps dominate)."""
        if not self.total:
            return 0.0
        part = self.step / self.total
        return 0.5 * part if self.stage == "stage_1" else 0.5 + 0.5 * part

    def text(self) -> str:
        return f"castex: {self.stage} step {self.step}/{self.total}" if self.total else "castex: preparing"


class LocalJob:
    """``castex texture|refine`` in a subprocess of its own session (Blender's Ctrl-C does not reach it)."""

    def __init__(self, argv: list[str], log_path: Path, cwd: Path):
        self.argv = argv
        self.log_path = log_path
        self.progress = Progress()
        self._read = 0
        self.cancel_sent: float | None = None
        self.cancel_seconds: float | None = None  # from SIGINT to castex's exit
        self._log = open(log_path, "wb")
        try:
            self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT, cwd=cwd,
                                         env=environment(), start_new_session=True)
        except OSError as exc:
            self._log.close()
            raise JobError(f"error: castex executable: {argv[0]} does not start ({exc.strerror}); "
                           "fix the path in the add-on preferences") from None

    def poll(self) -> int | None:
        """castex's exit status, or None while it runs; reads new output into :attr:`progress`."""
        code = self.proc.poll()
        self._feed()
        if code is not None:
            if self.cancel_sent is not None and self.cancel_seconds is None:
                self.cancel_seconds = time.monotonic() - self.cancel_sent
            self._log.close()
        return code

    def _feed(self) -> None:
        with open(self.log_path, "rb") as f:
            f.seek(self._read)
            chunk = f.read()
        cut = max(chunk.rfind(b"\n"), chunk.rfind(b"\r")) + 1  # whole lines (or tqdm redraws) only
        self._read += cut
        self.progress.feed(chunk[:cut].decode("utf-8", "replace"))

    def cancel(self) -> None:
        """SIGINT, like Ctrl-C in a terminal: castex checkpoints at the next step and exits 130."""
        if self.proc.poll() is None and self.cancel_sent is None:
            self.cancel_sent = time.monotonic()
            os.kill(self.proc.pid, signal.SIGINT)

    def kill(self) -> None:
        """The last resort when castex ignores SIGINT (Blender quitting): SIGKILL its process group."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def message(self) -> str:
        return error_line(self.log_path.read_text(encoding="utf-8", errors="replace")) or ""


# Answers that mean "try again" (Prefect's client retries 408, 429, 502 and 503: prefect/client/base.py); the
# waits between tries, 7.5 s in all unless the server's Retry-After asks for longer (honoured up to MAX_RETRY_AFTER_S
# a try): the calls run on Blender's main thread, so the waits stay bounded and short.
TRANSIENT_CODES = (408, 429, 502, 503)
RETRY_DELAYS_S = (0.5, 1.0, 2.0, 4.0)
MAX_RETRY_AFTER_S = 10.0


def _retry_after_s(header: str | None, default: float) -> float:
    """Seconds to wait: a Retry-After of whole seconds (capped at MAX_RETRY_AFTER_S), else ``default``."""
    try:
        return min(max(float(header), 0.0), MAX_RETRY_AFTER_S) if header is not None else default
    except ValueError:  # an HTTP date: not worth parsing for a wait this short
        return default


class PrefectJob:
    """A flow run of a castex deployment on the user's Prefect server (REST API; the worker must see the
    job folder's paths: the same machine or a shared file system)."""

    FINAL = ("COMPLETED", "FAILED", "CRASHED", "CANCELLED")

    def __init__(self, api_url: str, deployment: str, parameters: dict, timeout: float = 30.0):
        self.api = api_url.rstrip("/")
        self.timeout = timeout
        self.progress = Progress()
        self.cancel_sent: float | None = None
        self.cancel_seconds: float | None = None
        self.state = "SCHEDULED"
        self.state_message = ""
        flow_name, _, name = deployment.partition("/")
        if not flow_name or not name:
            raise JobError(f"error: Prefect deployment: {deployment!r} is not FLOW/DEPLOYMENT; use e.g. "
                           "texture_asset/texture-asset (prefect deployment ls lists them)")
        dep = self._call("GET", f"/deployments/name/{urllib.parse.quote(flow_name)}/{urllib.parse.quote(name)}",
                         what=f"deployment {deployment}")
        run = self._call("POST", f"/deployments/{dep['id']}/create_flow_run", {"parameters": parameters})
        self.flow_run_id = run["id"]
        self.flow_run_name = run.get("name", "")

    def _call(self, method: str, path: str, body: dict | None = None, what: str = "") -> dict | list:
        """One REST call; a transient answer (TRANSIENT_CODES: a busy SQLite server says 503, "database is locked")
        is retried after RETRY_DELAYS_S (or the server's Retry-After, at most MAX_RETRY_AFTER_S), as Prefect's own
        client retries them, before it becomes an error."""
        data = json.dumps(body).encode() if body is not None else None
        for delay in (*RETRY_DELAYS_S, None):
            req = urllib.request.Request(self.api + path, data=data, method=method,
                                         headers={"Content-Type": "application/json"})
            try:
                with urllib.request.urlopen(req, timeout=self.timeout) as r:
                    return json.loads(r.read() or b"null")
            except urllib.error.HTTPError as exc:
                if exc.code not in TRANSIENT_CODES or delay is None:
                    self._refuse(exc, path, what)
                time.sleep(_retry_after_s(exc.headers.get("Retry-After"), delay))
            except (urllib.error.URLError, OSError) as exc:
                raise JobError(f"error: Prefect server: {self.api} cannot be reached ({exc}); start it "
                               "(prefect server start) or fix the API URL in the add-on preferences") from None
        raise AssertionError("unreachable: the last try returns or raises")

    def _refuse(self, exc: urllib.error.HTTPError, path: str, what: str) -> NoReturn:
        if exc.code == 404 and what:
            raise JobError(f"error: Prefect deployment: {what} not found on {self.api}; deploy it "
                           "(prefect deploy --all in the castex checkout) or fix the name in the preferences") from None
        tried = f" (also after {len(RETRY_DELAYS_S)} retries)" if exc.code in TRANSIENT_CODES else ""
        raise JobError(f"error: Prefect server: {self.api}{path} answered {exc.code}{tried}; check the server") from None

    def poll(self) -> int | None:
        """0 once the run completed, 1 failed/crashed, 130 cancelled, None while scheduled/running."""
        run = self._call("GET", f"/flow_runs/{self.flow_run_id}")
        state = run.get("state") or {}
        self.state = run.get("state_type") or state.get("type") or "SCHEDULED"
        self.state_message = state.get("message") or ""
        logs = self._call("POST", "/logs/filter", {"logs": {"flow_run_id": {"any_": [self.flow_run_id]}},
                                                    "sort": "TIMESTAMP_ASC", "limit": 200})
        self.progress = Progress()
        self.progress.feed("\n".join(entry.get("message", "") for entry in logs))
        if self.state not in self.FINAL:
            return None
        if self.cancel_sent is not None and self.cancel_seconds is None:
            self.cancel_seconds = time.monotonic() - self.cancel_sent
        return {"COMPLETED": 0, "CANCELLED": 130}.get(self.state, 1)

    def cancel(self) -> None:
        if self.cancel_sent is None:
            self.cancel_sent = time.monotonic()
            self._call("POST", f"/flow_runs/{self.flow_run_id}/set_state",
                       {"state": {"type": "CANCELLING", "message": "cancelled from Blender"}})

    def kill(self) -> None:
        self.cancel()

    def message(self) -> str:
        text = self.state_message.strip().splitlines()
        return (f"error: Prefect flow run {self.flow_run_name}: {self.state.lower()}"
                + (f": {text[-1]}" if text else "") + "; see the run in the Prefect UI")
