"""Prompt handling: view-dependent prompt variants and T5 text encoding.

View variants (DESIGN §4): ``"<prompt>, <suffix>"`` for the five variants
``front``, ``side``, ``back``, and ``top`` / ``bottom`` when the camera is high
above or below the object. Two wordings (``guidance.view_prompt_wording``):

- ``castex``: front view, side view, back view, overhead view, bottom view;
- ``public``: front view, side view, backside view, top view, bottom view (the
  public CasTex code's words).

Which variant a view gets (``guidance.view_prompts``):

- ``object``: from the camera's azimuth/elevation in the mesh frame
  (castex.camera: azimuth 0° looks at the object's front, camera on +Z, the glTF
  forward axis; azimuth grows counter-clockwise seen from above; elevation > 0
  means the camera is above). "front view" then really shows the mesh's +Z side.
- ``camera``: as the public code — labels come from the camera's azimuth in the
  *world* while the mesh is turned randomly about the up axis each view, so the
  front/side/back labels say nothing about which side of the mesh is seen (only
  top/bottom, which depend on elevation alone, carry information). castex keeps
  the mesh still, so this is reproduced by drawing the world azimuth as the mesh
  azimuth plus a uniform random turn (:func:`label_azimuth`).
- ``none``: the bare prompt for every view.
"""

from __future__ import annotations

import torch

VIEW_VARIANTS = ("front", "side", "back", "top", "bottom")
VIEW_PROMPT_MODES = ("object", "camera", "none")
WORDINGS = {
    "castex": {"front": "front view", "side": "side view", "back": "back view",
               "top": "overhead view", "bottom": "bottom view"},
    "public": {"front": "front view", "side": "side view", "back": "backside view",
               "top": "top view", "bottom": "bottom view"},
}
IF_MAX_LENGTH = 77  # IF's T5 was trained on 77-token prompts (diffusers IFPipeline.encode_prompt)


def view_prompts(prompt: str, mode: str | bool = "object", wording: str = "castex") -> dict[str, str]:
    """Variant name → text to encode; ``{"": prompt}`` when view prompts are off
    (``mode`` ``"none"`` or False; True means ``"object"``)."""
    prompt = prompt.strip()
    if mode is False or mode == "none":
        return {"": prompt}
    if wording not in WORDINGS:
        raise ValueError(f"unknown view-prompt wording {wording!r}; expected one of {tuple(WORDINGS)}")
    return {v: f"{prompt}, {WORDINGS[wording][v]}" for v in VIEW_VARIANTS}


def label_azimuth(azimuth_deg: torch.Tensor, mode: str, generator: torch.Generator | None = None,
                  light_rotation_deg: torch.Tensor | None = None, turn: str = "random") -> torch.Tensor:
    """The azimuths ``[B]`` view labels are computed from: the mesh-frame azimuth for ``object``
    (and ``none``), the world azimuth of a turned mesh for ``camera``. ``turn="random"``: mesh
    azimuth + U(0°, 360°) per view, drawn from ``generator`` (the optimization's, so resumes agree);
    ``turn="light"`` (``guidance.view_prompt_turn``, the public code): the turn is the view's light
    rotation ``[B]``. castex turns the environment by ρ about +Y (castex.render.shading.rotate_y adds ρ
    to a direction's azimuth); the public code turns the mesh instead, with its light fixed in the
    world, so the world azimuth of a camera at mesh azimuth a is a − ρ."""
    if mode != "camera":
        return azimuth_deg
    if turn == "light":
        if light_rotation_deg is None:
            raise ValueError("view_prompt_turn=light needs the views' light rotation")
        rho = torch.as_tensor(light_rotation_deg).to(azimuth_deg.device, azimuth_deg.dtype)
        return torch.remainder(azimuth_deg - rho, 360.0)
    if turn != "random":
        raise ValueError(f"unknown view_prompt_turn {turn!r}; expected 'random' or 'light'")
    turn = torch.rand(azimuth_deg.shape, generator=generator) * 360.0
    return torch.remainder(azimuth_deg + turn.to(azimuth_deg.device, azimuth_deg.dtype), 360.0)


def view_variant_names(azimuth_deg: torch.Tensor, elevation_deg: torch.Tensor, front_deg: float = 45.0,
                       overhead_deg: float = 45.0) -> list[str]:
    """Variant per view for ``[B]`` azimuths/elevations (degrees).

    |elevation| ≥ ``overhead_deg`` → ``top``/``bottom``; else azimuth within
    ±``front_deg`` of 0° → ``front``, within ±``front_deg`` of 180° → ``back``,
    otherwise ``side``.
    """
    az = torch.as_tensor(azimuth_deg, dtype=torch.float64).reshape(-1)
    el = torch.as_tensor(elevation_deg, dtype=torch.float64).reshape(-1)
    if az.shape != el.shape:
        raise ValueError(f"azimuth {tuple(az.shape)} and elevation {tuple(el.shape)} differ in size")
    a = torch.remainder(az + 180.0, 360.0) - 180.0  # (-180, 180]
    names = []
    for ai, ei in zip(a.tolist(), el.tolist()):
        if ei >= overhead_deg:
            names.append("top")
        elif ei <= -overhead_deg:
            names.append("bottom")
        elif abs(ai) <= front_deg:
            names.append("front")
        elif abs(ai) >= 180.0 - front_deg:
            names.append("back")
        else:
            names.append("side")
    return names


def preprocess_text(text: str) -> str:
    """IF's default text preprocessing (``clean_caption=False``): lower-case and strip."""
    return text.lower().strip()


@torch.no_grad()
def encode_texts(tokenizer, text_encoder, texts: list[str], max_length: int = IF_MAX_LENGTH) -> torch.Tensor:
    """T5 last hidden states ``[N, L, D]`` (fp32, CPU) for ``texts``, tokenized like IFPipeline.encode_prompt:
    padded to ``max_length`` tokens with the attention mask passed to the encoder."""
    batch = tokenizer([preprocess_text(t) for t in texts], padding="max_length", max_length=max_length,
                      truncation=True, add_special_tokens=True, return_tensors="pt")
    device = next(text_encoder.parameters()).device
    out = text_encoder(batch.input_ids.to(device), attention_mask=batch.attention_mask.to(device))
    return out[0].float().cpu()
