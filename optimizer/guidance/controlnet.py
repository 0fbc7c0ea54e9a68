"""A ControlNet in the guidance's UNet call (landmark-locked guidance, beyond the paper).

HeadStudio conditions Stable Diffusion on the FLAME head's own facial landmarks through a
ControlNet, so that what SDS paints as eyes and mouth lands on the rig's eyes and mouth in
every expression. :class:`ControlledNoisePredictor` wraps the UNet noise predictor: per call
the ControlNet (a diffusers ``ControlNetModel``; for SD 1.5 a MediaPipe-face one such as
``CrucibleAI/ControlNetMediaPipeFace``) turns ``(x_t, t, text, conditioning image)`` into
residuals for the UNet's down and middle blocks, scaled by ``guidance.controlnet_scale``.
The conditioning image of the iteration (the annotation of ``optimizer.landmarks``) is set
before the call (:meth:`ControlledNoisePredictor.set_control`); the guided call batches
unconditional and conditional halves, so the image is repeated to the call's batch. Still one
UNet pass per iteration (the ControlNet's is beside it).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .loading import check_model_folder, load_component

__all__ = ["ControlledNoisePredictor", "load_controlnet"]

CONTROLNET_FOLDER = ("config.json",)


def load_controlnet(source: str, device: torch.device, dtype: torch.dtype):
    """A diffusers ``ControlNetModel`` from a hub id or a folder (``save_pretrained``'s layout)."""
    from diffusers import ControlNetModel

    check_model_folder(source, CONTROLNET_FOLDER, "ControlNet")
    model = load_component(
        source, "ControlNet", lambda: ControlNetModel.from_pretrained(source, torch_dtype=dtype)
    )
    return model.to(device).eval().requires_grad_(False)


class ControlledNoisePredictor:
    """``predictor`` (a :class:`~optimizer.guidance.sds.UNetNoisePredictor`) with a ControlNet's
    residuals added to its UNet call."""

    def __init__(self, predictor, controlnet, scale: float = 1.0) -> None:
        self.predictor = predictor
        self.controlnet = controlnet
        self.scale = float(scale)
        self.alphas_cumprod = predictor.alphas_cumprod
        self._control: Tensor | None = None

    def set_control(self, image: Tensor | None) -> None:
        """The conditioning images ``(B, 3, H, W)`` in ``[0, 1]`` of the next call(s) (None: no control)."""
        self._control = image

    @torch.no_grad()
    def __call__(self, x_t: Tensor, t: Tensor, embeddings: Tensor) -> Tensor:
        control = self._control
        if control is None:
            return self.predictor(x_t, t, embeddings)
        if x_t.shape[0] % control.shape[0]:
            raise ValueError(
                f"conditioning images for a batch of {control.shape[0]}, called with {x_t.shape[0]}"
            )
        control = control.repeat(x_t.shape[0] // control.shape[0], 1, 1, 1)
        dtype = self.controlnet.dtype
        down, mid = self.controlnet(
            x_t.to(dtype),
            t,
            encoder_hidden_states=embeddings.to(dtype),
            controlnet_cond=control.to(dtype),
            conditioning_scale=self.scale,
            return_dict=False,
        )
        return self.predictor(x_t, t, embeddings, residuals=(down, mid))
