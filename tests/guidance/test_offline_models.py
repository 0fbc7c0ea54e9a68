def test_offline_models_load_through_the_library_classes(offline_models):
    from diffusers import StableDiffusionPipeline
    from transformers import CLIPModel, CLIPTokenizer, SamModel, SamProcessor

    pipe = StableDiffusionPipeline.from_pretrained(offline_models["sd"])
    assert pipe.vae.config.scaling_factor == 0.18215
    assert 2 ** (len(pipe.vae.config.block_out_channels) - 1) == 8  # SD's 8x latent downsampling
    image = pipe("a zombie", num_inference_steps=2, height=64, width=64, output_type="np").images
    assert image.shape == (1, 64, 64, 3)
    tok = CLIPTokenizer.from_pretrained(offline_models["sd"], subfolder="tokenizer")
    ids = tok("a photo of the face of a wizard wearing a hat").input_ids
    assert ids[0] == tok.bos_token_id and ids[-1] == tok.eos_token_id
    assert (
        tok.decode(ids, skip_special_tokens=True).strip()
        == "a photo of the face of a wizard wearing a hat"
    )
    assert len(ids) < len("a photo of the face of a wizard wearing a hat") + 2  # merges apply
    SamModel.from_pretrained(offline_models["sam"])
    SamProcessor.from_pretrained(offline_models["sam"])
    CLIPModel.from_pretrained(offline_models["clip"])
