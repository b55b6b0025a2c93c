"""castex for Blender: texture or refine the selected objects from the 3D viewport sidebar.

The operator ``castex.texture_selected`` exports the selection (transforms and
materials, Blender's own glTF exporter) into a job folder, runs ``castex texture``
/ ``castex refine`` on it in a subprocess — or as a flow run of a Prefect
deployment — shows castex's progress in the status bar, cancels with Esc
(SIGINT: castex checkpoints and exits 130; pressing again resumes) and, when the
run succeeds, applies the maps in place (:mod:`.apply`). Blender's Python never
imports castex or torch.

The job folder's name is a hash of the exported scene and every setting, so a
second press with the same inputs reuses the run folder and castex serves every
stage from its cache.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, PointerProperty, StringProperty

from . import apply as apply_mod
from . import runner

MAP_ITEMS = [(m, m.capitalize(), f"optimize the {m} map") for m in ("albedo", "roughness", "metallic", "normal")]
DEFAULT_CACHE = os.path.join("~", ".cache", "castex", "blender-jobs")
LAST: dict = {}  # the last job's outcome (tests read it): exit code, cancel seconds, job folder, report
_CHOICES: dict[str, dict[str, list]] = {}  # castex command → {"presets": [...], "profiles": [...]} (enum items)


def _prefs(context=None) -> "CastexPreferences":
    return (context or bpy.context).preferences.addons[__package__].preferences


def castex_command(context=None) -> list[str]:
    """The castex argv prefix from the preferences (:func:`runner.find_castex`)."""
    return runner.find_castex(_prefs(context).castex_path)


def _load_choices(command: list[str]) -> dict[str, list]:
    """Preset names (``castex config presets``) and export profiles (``castex plugins``), asked once per command."""
    key = "\0".join(command)
    if key not in _CHOICES:
        presets = runner.list_presets(command)
        profiles = []
        import subprocess

        res = subprocess.run([*command, "plugins"], capture_output=True, text=True, timeout=120,
                             env=runner.environment())
        section = False
        for line in res.stdout.splitlines():
            if not line.startswith(" "):
                section = line.strip() == "export_profile:"
            elif section and line.split() and line.split()[0] in runner.APPLIED_PROFILES:
                name = line.split()[0]  # only the profiles whose maps go back into a Blender material
                profiles.append((name, name, line.split("]", 1)[-1].strip()))
        # Blender keeps only references to enum strings: the lists live in _CHOICES for the session
        _CHOICES[key] = {"presets": [(p, p, f"castex preset {p}") for p in presets],
                         "profiles": profiles or [("gltf", "gltf", "glTF metallic-roughness")]}
    return _CHOICES[key]


def _choices(kind: str) -> list:
    try:
        return _load_choices(castex_command())[kind]
    except Exception:  # drawing must never fail: the panel shows why instead
        return [("", "(castex not found)", "set the castex executable in the add-on preferences")]


def _preset_items(self, context):
    return _choices("presets")


def _profile_items(self, context):
    return _choices("profiles")


class CastexPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    run_via: EnumProperty(name="Run with", items=[
        ("EXECUTABLE", "castex executable", "run castex in a subprocess on this machine"),
        ("PREFECT", "Prefect deployment", "create a flow run of a deployment on your Prefect server and poll it"),
    ], default="EXECUTABLE")
    castex_path: StringProperty(name="castex executable or venv", subtype="FILE_PATH", default="",
                                description="the castex executable or its virtual environment; empty: castex on PATH")
    prefect_api_url: StringProperty(name="Prefect API URL",
                                    default=os.environ.get("PREFECT_API_URL", "http://127.0.0.1:4200/api"))
    deployment: StringProperty(name="Deployment", default="texture_asset/texture-asset",
                               description="FLOW/DEPLOYMENT of castex's texture_asset flow (prefect.yaml)")
    cache_dir: StringProperty(name="Job folders", subtype="DIR_PATH", default=DEFAULT_CACHE,
                              description="where exported scenes and castex's run folders are kept (castex's cache)")
    pack_images: BoolProperty(name="Pack images into the .blend", default=True)

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "run_via")
        if self.run_via == "EXECUTABLE":
            col.prop(self, "castex_path")
        else:
            col.prop(self, "prefect_api_url")
            col.prop(self, "deployment")
            col.label(text="The worker must see the job folder (same machine or a shared file system).")
        col.prop(self, "cache_dir")
        col.prop(self, "pack_images")


class CastexSettings(bpy.types.PropertyGroup):
    prompt: StringProperty(name="Prompt", default="", description="what the texture should show")
    preset: EnumProperty(name="Preset", items=_preset_items, description="castex preset (castex config presets)")
    texture_size: IntProperty(name="Texture size", default=0, min=0, max=8192,
                              description="texels per side; 0: the preset's")
    seed: IntProperty(name="Seed", default=0, min=0)
    maps: EnumProperty(name="Maps to train", items=MAP_ITEMS, options={"ENUM_FLAG"},
                       default={"albedo", "roughness", "metallic", "normal"})
    mode: EnumProperty(name="Mode", items=[
        ("texture", "Texture", "new textures from the prompt (castex texture)"),
        ("refine", "Refine current material", "refine the object's own maps (castex refine)"),
    ], default="texture")
    export_profile: EnumProperty(name="Export profile", items=_profile_items,
                                 description="which map files castex writes (castex plugins: export_profile)")
    overrides: StringProperty(name="Overrides", default="",
                              description="extra castex config overrides, KEY=VALUE separated by spaces")


def _settings(context) -> runner.Settings:
    s = context.scene.castex
    order = [m for m, _, _ in MAP_ITEMS]
    return runner.Settings(prompt=s.prompt, preset=s.preset, mode=s.mode, texture_size=s.texture_size, seed=s.seed,
                           maps=tuple(m for m in order if m in s.maps), export_profile=s.export_profile or "gltf",
                           overrides=tuple(s.overrides.split()))


def _export_selection(objects: list, path: Path) -> None:
    """Blender's glTF exporter on exactly ``objects`` (world transforms, materials); the selection and
    active object are restored afterwards.

    Modifiers are not applied: castex textures each object's own mesh, whose UVs the new maps are laid
    out on (the modifiers keep acting on top, their UVs derived from those), and the export stays
    byte-identical from press to press — a Bevel's evaluated UVs differ in the last bit between two
    evaluations (measured, Blender 5.0.1), which would defeat castex's cache and resume."""
    view_layer = bpy.context.view_layer
    before = [o for o in view_layer.objects if o.select_get()]
    active = view_layer.objects.active
    try:
        for o in view_layer.objects:
            o.select_set(o in objects)
        view_layer.objects.active = objects[0]
        bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLB", use_selection=True,
                                  export_apply=False, export_materials="EXPORT", export_cameras=False,
                                  export_lights=False, export_extras=False, export_animations=False)
    finally:
        for o in view_layer.objects:
            o.select_set(o in before)
        view_layer.objects.active = active


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class CASTEX_OT_texture_selected(bpy.types.Operator):
    """Texture (or refine) the selected objects with castex and apply the result in place"""

    bl_idname = "castex.texture_selected"
    bl_label = "Texture selected with castex"
    bl_options = {"REGISTER"}

    synchronous: BoolProperty(default=False, options={"HIDDEN", "SKIP_SAVE"},
                              description="test hook: run to the end in this call (no modal loop)")
    test_cancel_at_step: IntProperty(default=0, options={"HIDDEN", "SKIP_SAVE"},
                                     description="test hook: cancel once stage I reported this step")

    _timer = None

    @classmethod
    def poll(cls, context):
        return any(o.type == "MESH" for o in context.selected_objects)

    def _fail(self, message: str) -> set:
        LAST.update(report=message, status="error")
        self.report({"ERROR"}, message)
        return {"CANCELLED"}

    def _start(self, context) -> str | None:
        """Export and start castex; → an error line, or None when the job runs."""
        prefs = _prefs(context)
        self.objects = sorted((o for o in context.selected_objects if o.type == "MESH"), key=lambda o: o.name)
        no_uv = [o.name for o in self.objects if not o.data.uv_layers]
        if no_uv:
            return (f"error: {', '.join(no_uv)}: no UV map; unwrap it first (UV > Smart UV Project) — castex "
                    "keeps the object's UVs so the new maps fit it in place")
        settings = _settings(context)
        if prefs.run_via == "EXECUTABLE":
            command = castex_command(context)  # JobError when missing, before anything is exported
        cache = Path(bpy.path.abspath(prefs.cache_dir)).expanduser()
        cache.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".glb", dir=cache)
        os.close(fd)
        try:
            _export_selection(self.objects, Path(tmp))
            job = cache / settings.key(_sha256(Path(tmp)))
            job.mkdir(exist_ok=True)
            # castex names the exported materials and maps after the file's stem (M_<name>, T_<name>_…)
            glb = job / f"{bpy.path.clean_name(self.objects[0].name)}.glb"
            os.replace(tmp, glb)
        finally:
            Path(tmp).unlink(missing_ok=True)
        self.job_dir, self.run_dir, self.settings = job, job / "run", settings
        LAST.clear()
        LAST.update(job_dir=str(job), run_dir=str(self.run_dir), status="running")
        if prefs.run_via == "EXECUTABLE":
            argv = command + settings.cli_args(glb, self.run_dir)
            self.job = runner.LocalJob(argv, job / "castex.log", job)
        else:
            if settings.mode != "texture":
                return ("error: mode: refine has no Prefect deployment in castex's prefect.yaml; "
                        "run it with the castex executable")
            params = {"mesh": str(glb), "prompt": settings.prompt, "out": str(self.run_dir),
                      "preset": settings.preset, "overrides": settings.set_overrides(), "resume": True}
            self.job = runner.PrefectJob(prefs.prefect_api_url, prefs.deployment, params)
            LAST["flow_run_id"] = self.job.flow_run_id
        self.started = time.monotonic()
        return None

    def _status(self, context, text: str | None, fraction: float = 0.0) -> None:
        wm = context.window_manager
        try:
            if text is None:
                context.workspace.status_text_set(None)
                wm.progress_end()
            else:
                context.workspace.status_text_set(f"{text}   (Esc: cancel, resumable)")
                wm.progress_update(int(100 * fraction))
        except (AttributeError, RuntimeError):  # no window (background mode)
            pass

    def _tick(self, context) -> int | None:
        code = self.job.poll()
        p = self.job.progress
        LAST.update(progress=p.text(), resumed=dict(p.resumed), first_step=dict(p.first_step))
        if code is None:
            if self.test_cancel_at_step and p.stage == "stage_1" and p.step >= self.test_cancel_at_step:
                self.job.cancel()
            self._status(context, p.text(), p.fraction())
        return code

    def _finish(self, context, code: int) -> set:
        self._status(context, None)
        LAST.update(exit_code=code, cancel_seconds=self.job.cancel_seconds,
                    seconds=time.monotonic() - self.started)
        if code == 130:
            LAST.update(status="cancelled")
            self.report({"WARNING"}, "castex: cancelled; castex kept its checkpoint, press again to resume")
            return {"CANCELLED"}
        if code != 0:
            return self._fail(self.job.message() or f"error: castex exited {code}; see {self.job_dir / 'castex.log'}")
        try:
            made = apply_mod.apply_run(self.objects, self.run_dir, self.settings.prompt, _prefs(context).pack_images)
        except (apply_mod.ApplyError, OSError, ValueError, KeyError) as exc:
            return self._fail(str(exc) if str(exc).startswith("error:") else f"error: {self.run_dir}: {exc}")
        LAST.update(status="applied", materials=made)
        self.report({"INFO"}, f"castex: applied {len(made)} material(s) to {len(self.objects)} object(s)")
        return {"FINISHED"}

    def execute(self, context):
        LAST.clear()
        try:
            error = self._start(context)
        except runner.JobError as exc:
            return self._fail(str(exc))
        except (OSError, RuntimeError) as exc:  # the exporter or the file system: one line, no traceback
            return self._fail(f"error: export: {exc}".splitlines()[0])
        if error:
            return self._fail(error)
        if self.synchronous:
            try:
                while (code := self._tick(context)) is None:
                    time.sleep(0.2)
            except runner.JobError as exc:
                return self._fail(str(exc))
            return self._finish(context, code)
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.25, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC" and event.value == "PRESS":
            self.job.cancel()
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            code = self._tick(context)
        except runner.JobError as exc:
            code = None
            self._cleanup(context)
            return self._fail(str(exc))
        if code is None:
            return {"PASS_THROUGH"}
        self._cleanup(context)
        return self._finish(context, code)

    def _cleanup(self, context) -> None:
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None

    def cancel(self, context):  # Blender ends the modal operator (file load, quit): stop castex too
        self._cleanup(context)
        self.job.cancel()


class CASTEX_OT_refresh(bpy.types.Operator):
    """Ask castex again for its presets and export profiles"""

    bl_idname = "castex.refresh_choices"
    bl_label = "Refresh castex presets"

    def execute(self, context):
        _CHOICES.clear()
        try:
            _load_choices(castex_command(context))
        except runner.JobError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return {"FINISHED"}


class CASTEX_PT_panel(bpy.types.Panel):
    bl_label = "castex"
    bl_idname = "CASTEX_PT_panel"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "castex"

    def draw(self, context):
        s = context.scene.castex
        layout = self.layout
        layout.prop(s, "mode", expand=True)
        layout.prop(s, "prompt")
        row = layout.row(align=True)
        row.prop(s, "preset")
        row.operator(CASTEX_OT_refresh.bl_idname, text="", icon="FILE_REFRESH")
        layout.prop(s, "texture_size")
        layout.prop(s, "seed")
        layout.label(text="Maps to train:")
        layout.row(align=True).prop(s, "maps")
        layout.prop(s, "export_profile")
        layout.prop(s, "overrides")
        n = sum(o.type == "MESH" for o in context.selected_objects)
        layout.operator(CASTEX_OT_texture_selected.bl_idname,
                        text=f"{'Refine' if s.mode == 'refine' else 'Texture'} {n} selected", icon="TEXTURE")
        if LAST.get("status") in ("running", "cancelled", "error", "applied"):
            layout.label(text=f"last: {LAST.get('status')} {LAST.get('progress', '')}")


CLASSES = (CastexPreferences, CastexSettings, CASTEX_OT_texture_selected, CASTEX_OT_refresh, CASTEX_PT_panel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.castex = PointerProperty(type=CastexSettings)


def unregister():
    del bpy.types.Scene.castex
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
    _CHOICES.clear()
