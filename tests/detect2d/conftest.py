"""Tiny randomly initialised OWLv2 / OWL-ViT / Grounding DINO checkpoints, built offline once per
session (see docs/detectors.md): no weights are downloaded, but the real
``from_pretrained(local_files_only=True)``, batching and post-processing code runs."""

from __future__ import annotations

from pathlib import Path

import pytest

#: Words the tiny BERT vocabulary knows (enough for every default caption).
BERT_WORDS = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "a", "photo", "of", "person", "car", "truck", "bus",
              "trailer", "construction", "vehicle", "pedestrian", "motorcycle", "bicycle", "traffic", "cone",
              "barrier"]


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2 / CLIP byte -> printable unicode table (256 entries)."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    extra = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + extra)
            extra += 1
    return dict(zip(bs, (chr(c) for c in cs)))


def tiny_clip_tokenizer():
    """514-token byte-level CLIP tokenizer, no merges: every string tokenises char by char."""
    from transformers import CLIPTokenizer

    chars = list(_bytes_to_unicode().values())
    vocab = {ch: i for i, ch in enumerate(chars)}
    vocab.update({ch + "</w>": len(chars) + i for i, ch in enumerate(chars)})
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    return CLIPTokenizer(vocab=vocab, merges=[], model_max_length=32)


def _owl(kind: str, out: Path) -> Path:
    import torch
    from transformers import (Owlv2Config, Owlv2ForObjectDetection, Owlv2ImageProcessorPil, Owlv2Processor,
                              OwlViTConfig, OwlViTForObjectDetection, OwlViTImageProcessorPil, OwlViTProcessor)

    tok = tiny_clip_tokenizer()
    text = dict(vocab_size=len(tok), hidden_size=32, intermediate_size=37, num_hidden_layers=2, num_attention_heads=4,
                max_position_embeddings=32, bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id,
                pad_token_id=tok.pad_token_id)
    vision = dict(image_size=64, patch_size=16, hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                  num_attention_heads=4)
    torch.manual_seed(0)
    if kind == "owlv2":
        model = Owlv2ForObjectDetection(Owlv2Config(text_config=text, vision_config=vision, projection_dim=32))
        processor = Owlv2Processor(image_processor=Owlv2ImageProcessorPil(size={"height": 64, "width": 64}), tokenizer=tok)
    else:
        model = OwlViTForObjectDetection(OwlViTConfig(text_config=text, vision_config=vision, projection_dim=32))
        size = {"height": 64, "width": 64}
        processor = OwlViTProcessor(image_processor=OwlViTImageProcessorPil(size=size, crop_size=size), tokenizer=tok)
    # A random box head saturates the sigmoid (zero-area or image-sized boxes). Shrinking its last
    # layer leaves each patch predicting about its own grid cell (OWL's box bias), so the random
    # model yields a realistic spread of overlapping, in-image boxes for the tests.
    with torch.no_grad():
        model.box_head.dense2.weight.mul_(0.05)
        model.box_head.dense2.bias.zero_()
    model.save_pretrained(out)
    processor.save_pretrained(out)
    return out


def _grounding_dino(out: Path) -> Path:
    import torch
    from transformers import (BertConfig, BertTokenizer, GroundingDinoConfig, GroundingDinoForObjectDetection,
                              GroundingDinoImageProcessorPil, GroundingDinoProcessor, SwinConfig)

    tok = BertTokenizer(vocab={w: i for i, w in enumerate(BERT_WORDS)})  # vocab=, not vocab_file= (transformers 5)
    cfg = GroundingDinoConfig(
        backbone_config=SwinConfig(image_size=64, patch_size=4, embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1],
                                   window_size=7, out_features=["stage2", "stage3", "stage4"], out_indices=[2, 3, 4]),
        text_config=BertConfig(vocab_size=len(tok), hidden_size=32, num_hidden_layers=1, num_attention_heads=4,
                               intermediate_size=37, max_position_embeddings=64),
        d_model=32, encoder_layers=1, decoder_layers=2, encoder_ffn_dim=32, decoder_ffn_dim=32,
        encoder_attention_heads=2, decoder_attention_heads=2, num_queries=20, encoder_n_points=2,
        decoder_n_points=2, max_text_len=64,
    )
    torch.manual_seed(0)
    GroundingDinoForObjectDetection(cfg).save_pretrained(out)
    GroundingDinoProcessor(image_processor=GroundingDinoImageProcessorPil(size={"shortest_edge": 64, "longest_edge": 128}),
                           tokenizer=tok).save_pretrained(out)
    return out


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory) -> dict[str, Path]:
    """model type -> folder of a tiny random checkpoint (config.json, weights, processor, tokenizer)."""
    pytest.importorskip("transformers", reason="the hf backend needs the optional extra labelfactory[detectors]")
    pytest.importorskip("PIL", reason="the hf backend needs pillow (labelfactory[detectors])")
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    root = tmp_path_factory.mktemp("tiny_hf")
    return {
        "owlv2": _owl("owlv2", root / "owlv2"),
        "owlvit": _owl("owlvit", root / "owlvit"),
        "grounding-dino": _grounding_dino(root / "grounding-dino"),
    }
