import torch

from optimizer.guidance import ClipEmbedder


def test_embeddings_are_normalised_and_batched(offline_models):
    clip = ClipEmbedder(str(offline_models["clip"]), batch_size=2)
    images = torch.rand(5, 3, 80, 80, generator=torch.Generator().manual_seed(0))
    emb = clip.images(images)
    assert emb.shape == (5, 16)
    assert torch.allclose(emb.norm(dim=1), torch.ones(5), atol=1e-5)
    assert torch.allclose(
        emb[3], clip.images(images[3:4])[0], atol=1e-5
    )  # batching does not matter
    texts = clip.texts(
        ["a photo of the face of a zombie", "a photo of the face of Batman", "a hat"]
    )
    assert texts.shape == (3, 16) and torch.allclose(texts.norm(dim=1), torch.ones(3), atol=1e-5)
    assert not torch.allclose(texts[0], texts[1])
