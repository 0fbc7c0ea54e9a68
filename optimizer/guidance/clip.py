"""CLIP image and text embeddings (``transformers`` ``CLIPModel``), batched and L2-normalised."""

from __future__ import annotations

import torch
from torch import Tensor

from .loading import check_model_folder, load_component

__all__ = ["ClipEmbedder"]


def _features(output) -> Tensor:
    # transformers < 5 returns the projected features, 5.x an output whose pooler_output they are
    return output if isinstance(output, Tensor) else output.pooler_output


class ClipEmbedder:
    """``images(...)`` and ``texts(...)`` -> ``(N, D)`` unit vectors in CLIP's joint space."""

    def __init__(
        self,
        model: str = "openai/clip-vit-base-patch32",
        device: torch.device | str = "cpu",
        batch_size: int = 64,
    ) -> None:
        from transformers import CLIPModel, CLIPProcessor

        self.name = model
        self.device = torch.device(device)
        self.batch_size = batch_size
        check_model_folder(model, ("config.json",), "CLIP")
        self.processor = load_component(model, "CLIP", lambda: CLIPProcessor.from_pretrained(model))
        self.model = (
            load_component(model, "CLIP", lambda: CLIPModel.from_pretrained(model))
            .to(self.device)
            .eval()
        )

    @torch.no_grad()
    def images(self, images: Tensor) -> Tensor:
        """``(N, 3, H, W)`` RGB in ``[0, 1]`` -> ``(N, D)``."""
        out = []
        for s in range(0, len(images), self.batch_size):
            batch = (
                images[s : s + self.batch_size]
                .detach()
                .float()
                .clamp(0, 1)
                .permute(0, 2, 3, 1)
                .cpu()
                .numpy()
            )
            inputs = self.processor(images=list(batch), return_tensors="pt", do_rescale=False)
            feats = _features(
                self.model.get_image_features(pixel_values=inputs["pixel_values"].to(self.device))
            )
            out.append(torch.nn.functional.normalize(feats.float(), dim=-1))
        return torch.cat(out)

    @torch.no_grad()
    def texts(self, texts: list[str]) -> Tensor:
        """Captions -> ``(N, D)``."""
        out = []
        for s in range(0, len(texts), self.batch_size):
            inputs = self.processor(
                text=list(texts[s : s + self.batch_size]),
                return_tensors="pt",
                padding=True,
                truncation=True,
            )
            inputs = {k: v.to(self.device) for k, v in inputs.items()}
            feats = _features(self.model.get_text_features(**inputs))
            out.append(torch.nn.functional.normalize(feats.float(), dim=-1))
        return torch.cat(out)
