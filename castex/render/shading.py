"""Differentiable split-sum PBR shading (metallic-roughness), the same code on CPU and CUDA.

Per shaded point (all ``[P, …]``, world space, +Y up):

- normal mapping: tangent-space normal ``n_ts`` (glTF/OpenGL: +Y of the map along
  the bitangent ``b = w · cross(n, t)``) → ``n = normalize(t·x + b·y + n·z)``;
- diffuse  = (1 − m) · kd · irradiance(n)          (irradiance already divided by π);
- ``diffuse_only`` (the public code's ``--diffuse_only`` ablation): kd · irradiance(n),
  no specular lobe and no metallic weighting — a Lambertian dielectric;
- specular = prefiltered(d, roughness) · (F0·A + B), F0 = 0.04·(1 − m) + m·kd,
  (A, B) = DFG(n·v, roughness), r = reflect(−v, n); the prefiltered map is read in the
  lobe's dominant direction ``d = normalize(lerp(n, r, s))``, s = (1 − α)(√(1 − α) + α),
  α = roughness² (Lagarde & de Rousiers, "Moving Frostbite to PBR", 2014, §4.9.3): a rough
  GGX lobe leans toward the normal, which the split sum's N = V = R prefilter ignores
  (measured against Mitsuba, tests/test_render_mitsuba.py: rough metal 0.6 +6 dB).

Light rotation θ about +Y turns the environment, so lookups use R_y(−θ)·d.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .light import EnvLight
from .splitsum import lookup_dfg


def perturb_normal(n_geo: torch.Tensor, tangent: torch.Tensor, sign: torch.Tensor, n_ts: torch.Tensor) -> torch.Tensor:
    """World normals ``[P, 3]`` from geometric normals, tangents ``[P, 3]``, handedness ``[P]`` and map normals ``[P, 3]``."""
    bitangent = sign.unsqueeze(-1) * torch.linalg.cross(n_geo, tangent)
    n = tangent * n_ts[:, 0:1] + bitangent * n_ts[:, 1:2] + n_geo * n_ts[:, 2:3]
    return F.normalize(n, dim=-1, eps=1e-12)


def rotate_y(d: torch.Tensor, cos_a: torch.Tensor, sin_a: torch.Tensor) -> torch.Tensor:
    """Rotate directions ``[P, 3]`` about +Y by per-point angles given as cos/sin ``[P]``."""
    x, y, z = d.unbind(-1)
    return torch.stack([cos_a * x + sin_a * z, y, -sin_a * x + cos_a * z], -1)


def shade(
    kd: torch.Tensor,
    roughness: torch.Tensor,
    metallic: torch.Tensor,
    n: torch.Tensor,
    v: torch.Tensor,
    light: EnvLight,
    light_rotation: tuple[torch.Tensor, torch.Tensor] | None = None,
    specular: bool = True,
    diffuse_only: bool = False,
) -> torch.Tensor:
    """Outgoing linear radiance ``[P, 3]``.

    kd ``[P, 3]`` linear albedo, roughness / metallic ``[P, 1]``, n / v ``[P, 3]`` unit
    shading normal and direction to the eye; ``light_rotation`` = (cos, sin) ``[P]`` of
    the *environment* rotation about +Y (the lookup uses the inverse rotation).
    """
    def to_light(d: torch.Tensor) -> torch.Tensor:
        if light_rotation is None:
            return d
        c, s = light_rotation
        return rotate_y(d, c, -s)

    if diffuse_only:
        return kd * light.diffuse(to_light(n))
    metallic = metallic.clamp(0.0, 1.0)
    rough = roughness.clamp(0.0, 1.0)
    diffuse = (1.0 - metallic) * kd * light.diffuse(to_light(n))
    if not specular:
        return diffuse
    n_dot_v = (n * v).sum(-1, keepdim=True)
    r = 2.0 * n_dot_v * n - v
    nv = n_dot_v.clamp(1e-4, 1.0)
    dfg = lookup_dfg(light.dfg, nv[:, 0], rough[:, 0])  # [P, 2]
    f0 = 0.04 * (1.0 - metallic) + metallic * kd
    alpha = rough * rough
    lean = (1.0 - alpha) * (torch.sqrt((1.0 - alpha).clamp_min(1e-6)) + alpha)  # 1 for a mirror, 0 at roughness 1
    d = F.normalize(n + lean * (r - n), dim=-1)
    spec = light.specular_radiance(to_light(d), rough[:, 0]) * (f0 * dfg[:, 0:1] + dfg[:, 1:2])
    return diffuse + spec
