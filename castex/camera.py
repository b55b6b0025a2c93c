"""Pinhole cameras: look-at, the training sampler, the 20 evaluation views.

Conventions (stated once here):

- world: right-handed, +Y up (glTF); the front of an asset faces +Z;
- camera: OpenGL convention, it looks down its local -Z with +Y up and +X to the
  right; ``world_to_cam`` maps world points into that frame;
- orbit angles: **azimuth 0° puts the camera on +Z** (looking at the front of the
  asset), azimuth 90° puts it on +X, 180° on −Z (the back), 270° on −X;
  **elevation** is the angle
  above the XZ plane (positive = camera above, looking down);
- images: row 0 is the top of the image; square pixels, ``fov_deg`` is vertical.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from .errors import InputError
from .io import read_json

if TYPE_CHECKING:  # pragma: no cover
    from .config import RenderConfig

EVAL_VIEWS_JSON = Path(__file__).parent / "data" / "castex_eval_20_viewpoints.json"

# Blender's azimuth is measured from +X toward +Y in its Z-up world; after the
# glTF→Blender axis change (x, y, z)_gltf = (x, z, -y)_blender, Blender azimuth a
# is our azimuth a + 90° (derivation in docs/render.md).
BLENDER_TO_CASTEX_AZIMUTH = 90.0


@dataclass
class Cameras:
    """A batch of ``B`` pinhole cameras (OpenGL convention, see module docstring).

    world_to_cam ``[B, 4, 4]``; fov_deg ``[B]`` vertical field of view; eye
    ``[B, 3]`` camera position in world space; azimuth_deg / elevation_deg ``[B]``
    the orbit angles the camera was made from (for view-dependent prompts).
    """

    world_to_cam: torch.Tensor
    fov_deg: torch.Tensor
    eye: torch.Tensor
    azimuth_deg: torch.Tensor
    elevation_deg: torch.Tensor

    def __len__(self) -> int:
        return int(self.world_to_cam.shape[0])

    def to(self, device: torch.device | str) -> "Cameras":
        return Cameras(*(t.to(device) for t in self._fields()))

    def __getitem__(self, idx) -> "Cameras":
        if isinstance(idx, int):
            idx = slice(idx, idx + 1) if idx != -1 else slice(-1, None)
        return Cameras(*(t[idx] for t in self._fields()))

    def _fields(self) -> tuple[torch.Tensor, ...]:
        return (self.world_to_cam, self.fov_deg, self.eye, self.azimuth_deg, self.elevation_deg)

    @property
    def device(self) -> torch.device:
        return self.world_to_cam.device

    @property
    def cam_to_world(self) -> torch.Tensor:
        """``[B, 4, 4]`` inverse of world_to_cam (rigid, so R^T and -R^T t)."""
        rot = self.world_to_cam[:, :3, :3]
        out = torch.zeros_like(self.world_to_cam)
        out[:, :3, :3] = rot.transpose(1, 2)
        out[:, :3, 3] = self.eye
        out[:, 3, 3] = 1.0
        return out

    def projection(self, near: float = 0.01, far: float = 100.0) -> torch.Tensor:
        """``[B, 4, 4]`` OpenGL perspective matrix (square images)."""
        f = 1.0 / torch.tan(torch.deg2rad(self.fov_deg.to(torch.float64)) / 2)
        out = torch.zeros((len(self), 4, 4), dtype=torch.float64, device=self.device)
        out[:, 0, 0] = f
        out[:, 1, 1] = f
        out[:, 2, 2] = (far + near) / (near - far)
        out[:, 2, 3] = 2 * far * near / (near - far)
        out[:, 3, 2] = -1.0
        return out.to(self.world_to_cam.dtype)

    @staticmethod
    def cat(items: list["Cameras"]) -> "Cameras":
        return Cameras(*(torch.cat(ts) for ts in zip(*(c._fields() for c in items))))


def look_at(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor | None = None) -> torch.Tensor:
    """``[B, 4, 4]`` world_to_cam for cameras at ``eye [B, 3]`` looking at ``target [B, 3]``.

    ``up`` defaults to +Y; where the view direction is (anti)parallel to it (a
    camera straight above or below) -Z/+Z is used instead so the frame stays
    defined.
    """
    eye = eye.to(torch.float64)
    target = target.to(torch.float64).expand_as(eye)
    if up is None:
        up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64, device=eye.device).expand_as(eye)
    back = torch.nn.functional.normalize(eye - target, dim=-1)  # camera +Z (it looks down -Z)
    degenerate = torch.linalg.cross(up, back).norm(dim=-1) < 1e-9
    alt_up = torch.where(back[:, 1:2] > 0, torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64, device=eye.device),
                         torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64, device=eye.device))
    up = torch.where(degenerate[:, None], alt_up, up)
    right = torch.nn.functional.normalize(torch.linalg.cross(up, back), dim=-1)
    true_up = torch.linalg.cross(back, right)
    rot = torch.stack([right, true_up, back], dim=1)  # rows: camera axes in world coords
    out = torch.zeros((eye.shape[0], 4, 4), dtype=torch.float64, device=eye.device)
    out[:, :3, :3] = rot
    out[:, :3, 3] = -(rot @ eye[:, :, None])[:, :, 0]
    out[:, 3, 3] = 1.0
    return out


def orbit_cameras(
    azimuth_deg,
    elevation_deg,
    radius,
    fov_deg=30.0,
    target=(0.0, 0.0, 0.0),
) -> Cameras:
    """Cameras on a sphere around ``target`` looking at it.

    azimuth 0 = on +Z (front), 90 = on +X; elevation > 0 above. Arguments are
    scalars or 1-D sequences/tensors broadcast to a common length ``B``.
    Eye = target + r · (cos(el)·sin(az), sin(el), cos(el)·cos(az)).
    """
    az, el, r, fov = torch.broadcast_tensors(*(torch.as_tensor(x, dtype=torch.float64).reshape(-1)
                                              for x in (azimuth_deg, elevation_deg, radius, fov_deg)))
    a, e = torch.deg2rad(az), torch.deg2rad(el)
    tgt = torch.as_tensor(target, dtype=torch.float64).reshape(1, 3).expand(len(az), 3)
    eye = tgt + r[:, None] * torch.stack([torch.cos(e) * torch.sin(a), torch.sin(e), torch.cos(e) * torch.cos(a)], -1)
    w2c = look_at(eye, tgt)
    f32 = torch.float32
    return Cameras(w2c.to(f32), fov.to(f32).clone(), eye.to(f32), az.to(f32).clone(), el.to(f32).clone())


def sample_training_cameras(n: int, cfg: "RenderConfig", generator: torch.Generator) -> Cameras:
    """The paper's training distribution (DESIGN §4), configurable through ``cfg``.

    radius = cfg.radius · U(radius_scale), elevation U(cfg.elevation_deg),
    azimuth U(cfg.azimuth_deg), fov cfg.fov_deg. Draws from ``generator`` (CPU)
    so a resumed run reproduces the same views.
    """
    u = torch.rand((3, n), generator=generator, dtype=torch.float64)
    lerp = lambda lo_hi, t: lo_hi[0] + (lo_hi[1] - lo_hi[0]) * t  # noqa: E731
    radius = cfg.radius * lerp(cfg.radius_scale, u[0])
    elevation = lerp(cfg.elevation_deg, u[1])
    azimuth = lerp(cfg.azimuth_deg, u[2])
    return orbit_cameras(azimuth, elevation, radius, cfg.fov_deg)


def eval_cameras(extent: float = 2.0, path: Path | None = None) -> Cameras:
    """The 20 evaluation views (DESIGN §4) for an object of largest extent ``extent``.

    The JSON gives Blender (Z-up) azimuths from +X and a distance of 1.4 for a
    unit-extent object with a 35 mm lens on a 32 mm sensor; we convert azimuths to
    our convention (+90°) and scale the distance by ``extent``.
    """
    path = Path(path) if path is not None else EVAL_VIEWS_JSON
    try:
        data = read_json(path)
        views = data["views"]
        az = [float(v["azimuth_deg"]) + BLENDER_TO_CASTEX_AZIMUTH for v in views]
        el = [float(v["elevation_deg"]) for v in views]
        dist = float(data.get("camera_distance", 1.4))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"not a usable viewpoint file ({exc})", path=path,
                         hint="expected the layout of castex/data/castex_eval_20_viewpoints.json") from exc
    # Blender: 35 mm lens, 32 mm sensor (horizontal); square images, so vertical = horizontal
    fov = math.degrees(2 * math.atan(16.0 / 35.0))
    return orbit_cameras(torch.tensor(az), torch.tensor(el), dist * extent, fov)
