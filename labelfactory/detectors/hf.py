"""Open-vocabulary 2D detection with Hugging Face transformers: OWLv2, OWL-ViT, Grounding DINO.

Weights are loaded **only from a local directory** (``from_pretrained(model_path,
local_files_only=True)``); nothing is downloaded at run time. Needs the optional extra
``pip install labelfactory[detectors]`` (transformers, pillow).

* OWLv2 / OWL-ViT take one text query per (class, template) and score every image patch box
  against every query; the processor's post-processing keeps each box's best query, whose index
  maps back to its class. OWLv2 pads images to a square: its post-processing scales boxes by
  ``max(h, w)`` of the target size, so target sizes are the original image sizes and boxes are
  then clipped to the image.
* Grounding DINO takes one caption ``"a car. a truck. ..."`` and scores every query box against
  every text token. The processor's post-processing returns decoded phrases, not class ids, so
  classes come from the caption's name spans (mmdetection's positive-map rule): a box's class
  score is the mean token probability over that class name's tokens; the box takes its best
  class, is kept when that score exceeds ``box_threshold`` and the best token of the name exceeds
  ``text_threshold``. Boxes (normalised ``cx, cy, w, h`` of the unpadded image) are scaled to the
  original image size.

Cameras are batched ``batch_size`` images per forward pass.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labelfactory.classes import NUSCENES, Vocabulary
from labelfactory.data.frame import Camera, Frame
from labelfactory.detectors.base import Detections2D
from labelfactory.detectors.prompts import Caption, QuerySet
from labelfactory.detectors.registry import Backend
from labelfactory.errors import ConfigError, DataError

#: ``config.json`` ``model_type`` -> backend model type.
HF_MODEL_TYPES: dict[str, str] = {"owlv2": "owlv2", "owlvit": "owlvit", "grounding-dino": "grounding-dino"}

GET_WEIGHTS_FIX = (
    "download a checkpoint once on a machine with hub access, e.g. `hf download google/owlv2-base-patch16-ensemble "
    "--local-dir models/owlv2` (or IDEA-Research/grounding-dino-tiny, google/owlvit-base-patch32), copy the folder "
    "here and set detect2d.hf.model_path to it"
)


class HFConfig(BaseModel):
    """The transformers backend."""

    model_config = ConfigDict(extra="forbid")

    #: local checkpoint folder (config.json, weights, processor and tokenizer files).
    model_path: str | None = None
    #: "auto" reads ``model_type`` from the folder's config.json.
    model_type: Literal["auto", "owlv2", "owlvit", "grounding-dino"] = "auto"
    #: score a box needs (typical: OWL 0.1, Grounding DINO 0.35).
    box_threshold: float = Field(0.1, ge=0.0, le=1.0)
    #: Grounding DINO only: probability the best token of the class name needs.
    text_threshold: float = Field(0.25, ge=0.0, le=1.0)
    batch_size: int = Field(6, ge=1, description="camera images per forward pass")
    #: "cpu", "cuda", "cuda:N" or "auto" (CUDA when present); not "cpu": the stage asks for a GPU worker.
    device: str = "cpu"
    #: OWL queries: one per (class, template); `{name}` is the humanised class name.
    prompt_templates: list[str] = ["a photo of a {name}"]
    #: Grounding DINO caption phrase per class, joined as "a car. a truck. ...".
    caption_template: str = "a {name}"
    #: class -> words used in prompts instead of the humanised class name (e.g. pedestrian: person).
    prompt_names: dict[str, str] = {}


def _import_transformers():
    try:
        import torch
        import transformers
    except ImportError as exc:
        raise ConfigError(f"the hf detector needs transformers ({exc})", where="detect2d.backend",
                          fix="pip install 'labelfactory[detectors]'") from None
    return torch, transformers


def resolve_model(cfg: HFConfig) -> tuple[Path, str, dict]:
    """Check ``model_path`` and return (folder, model type, parsed config.json)."""
    if not cfg.model_path:
        raise ConfigError("the hf detector needs a local model folder", where="detect2d.hf.model_path",
                          fix=GET_WEIGHTS_FIX)
    path = Path(cfg.model_path).expanduser()
    config_file = path / "config.json"
    if not config_file.is_file():
        raise ConfigError(f"{path} is not a model folder (no config.json)", where="detect2d.hf.model_path",
                          fix=GET_WEIGHTS_FIX)
    try:
        hf_config = json.loads(config_file.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"unreadable config.json: {exc}", where=config_file, fix=GET_WEIGHTS_FIX) from None
    found = HF_MODEL_TYPES.get(hf_config.get("model_type", ""))
    if found is None:
        raise ConfigError(f"model_type {hf_config.get('model_type')!r} in {config_file} is not a supported "
                          f"open-vocabulary detector", where="detect2d.hf.model_path",
                          fix=f"use an {', '.join(HF_MODEL_TYPES)} checkpoint")
    if cfg.model_type != "auto" and cfg.model_type != found:
        raise ConfigError(f"detect2d.hf.model_type is {cfg.model_type!r} but {config_file} holds a {found!r} model",
                          where="detect2d.hf.model_type", fix=f"set it to 'auto' or {found!r}")
    return path, found, hf_config


def model_version(path: Path) -> str:
    """``"<folder name>@<12 hex>"``: sha256 over config.json and the weight files' names and sizes."""
    h = hashlib.sha256((path / "config.json").read_bytes())
    for f in sorted(p for p in path.iterdir() if p.suffix in (".safetensors", ".bin", ".pt")):
        h.update(f"{f.name}:{f.stat().st_size}".encode())
    return f"{path.name}@{h.hexdigest()[:12]}"


def load_image(camera: Camera):
    """The camera's image as an RGB PIL image; :class:`DataError` if missing, unreadable or not
    the calibrated size."""
    from PIL import Image, UnidentifiedImageError

    where = camera.image_path
    try:
        with Image.open(camera.image_path) as im:
            image = im.convert("RGB")
    except FileNotFoundError:
        raise DataError(f"camera {camera.name} image not found", where=where,
                        fix="check the dataset root and that the images were copied") from None
    except (UnidentifiedImageError, OSError) as exc:
        raise DataError(f"camera {camera.name} image unreadable: {exc}", where=where,
                        fix="re-copy the image (truncated or not an image file)") from None
    if image.size != (camera.width, camera.height):
        raise DataError(f"image is {image.size[0]}x{image.size[1]} but camera {camera.name} is calibrated for "
                        f"{camera.width}x{camera.height}", where=where,
                        fix="use the original (unresized) images or fix the camera size in the dataset")
    return image


class HFDetector:
    """:class:`~labelfactory.detectors.base.Detector2D` with a transformers zero-shot detector."""

    apply_nms = True

    def __init__(self, cfg: HFConfig, classes: tuple[str, ...], vocabulary: Vocabulary = NUSCENES):
        torch, transformers = _import_transformers()
        self.torch = torch
        self.cfg = cfg
        self.classes = tuple(classes)
        path, self.model_type, _ = resolve_model(cfg)
        self.name = f"hf:{self.model_type}"
        self.version = model_version(path)
        from labelfactory.models.device import resolve_device

        self.device = device = resolve_device(cfg.device, "detect2d.hf.device")
        try:
            self.processor = transformers.AutoProcessor.from_pretrained(str(path), local_files_only=True)
            self.model = transformers.AutoModelForZeroShotObjectDetection.from_pretrained(
                str(path), local_files_only=True).to(device).eval()
        except (OSError, ValueError, KeyError) as exc:
            raise ConfigError(f"cannot load the model from {path}: {exc}", where="detect2d.hf.model_path",
                              fix=GET_WEIGHTS_FIX) from None
        if self.model_type == "grounding-dino":
            self.caption = Caption.build(self.classes, cfg.caption_template, cfg.prompt_names, vocabulary)
            self._positive_map = self._caption_positive_map()
        else:
            self.queries = QuerySet.build(self.classes, cfg.prompt_templates, cfg.prompt_names, vocabulary)
            self._check_query_lengths()

    # -- prompts -------------------------------------------------------------------------------

    def _check_query_lengths(self) -> None:
        """Queries longer than the text tower would be truncated silently: refuse them."""
        limit = int(self.model.config.text_config.max_position_embeddings)
        tok = self.processor.tokenizer
        for q in self.queries.queries:
            n = len(tok(q).input_ids)
            if n > limit:
                raise ConfigError(f"prompt {q!r} is {n} tokens; the model's text encoder takes {limit}",
                                  where="detect2d.hf.prompt_templates", fix="use a shorter template or prompt name")

    def _caption_positive_map(self) -> np.ndarray:
        """(C, T) bool: which caption tokens belong to each class name."""
        enc = self.processor.tokenizer(self.caption.text, return_offsets_mapping=True)
        limit = int(self.model.config.max_text_len)
        if len(enc.input_ids) > limit:
            raise ConfigError(f"caption is {len(enc.input_ids)} tokens; the model takes {limit}",
                              where="detect2d.hf.caption_template", fix="use a shorter caption template or fewer classes")
        offsets = np.asarray(enc["offset_mapping"], dtype=np.int64).reshape(-1, 2)
        special = offsets[:, 1] <= offsets[:, 0]
        pos = np.zeros((len(self.caption.classes), len(offsets)), dtype=bool)
        for c, (start, end) in enumerate(self.caption.spans):
            pos[c] = (offsets[:, 0] >= start) & (offsets[:, 1] <= end) & ~special
            if not pos[c].any():
                raise ConfigError(f"class {self.caption.classes[c]!r} has no token in the caption", where="detect2d",
                                  fix="check detect2d.hf.prompt_names / caption_template")
        return pos

    # -- detection -----------------------------------------------------------------------------

    def detect(self, frame: Frame) -> Detections2D:
        parts = []
        cams = list(frame.cameras)
        for start in range(0, len(cams), self.cfg.batch_size):
            batch = cams[start:start + self.cfg.batch_size]
            images = [load_image(c) for c in batch]
            sizes = [(c.height, c.width) for c in batch]
            if self.model_type == "grounding-dino":
                parts.extend(self._grounding_dino(batch, images, sizes))
            else:
                parts.extend(self._owl(batch, images, sizes))
        return Detections2D.concat(parts)

    def _forward(self, inputs):
        inputs = inputs.to(self.device)
        with self.torch.inference_mode():
            return self.model(**inputs)

    def _owl(self, batch: list[Camera], images: list, sizes: list[tuple[int, int]]) -> list[Detections2D]:
        queries = list(self.queries.queries)
        inputs = self.processor(text=[queries] * len(images), images=images, return_tensors="pt", truncation=True)
        outputs = self._forward(inputs)
        results = self.processor.post_process_grounded_object_detection(
            outputs, threshold=self.cfg.box_threshold, target_sizes=sizes)
        owner = np.asarray(self.queries.query_class, dtype=object)
        return [
            Detections2D.for_camera(cam.name, r["boxes"].float().cpu().numpy(), r["scores"].float().cpu().numpy(),
                                    owner[r["labels"].cpu().numpy()])
            for cam, r in zip(batch, results)
        ]

    def _grounding_dino(self, batch: list[Camera], images: list, sizes: list[tuple[int, int]]) -> list[Detections2D]:
        inputs = self.processor(images=images, text=[self.caption.text] * len(images), return_tensors="pt")
        outputs = self._forward(inputs)
        probs = self.torch.sigmoid(outputs.logits).float().cpu().numpy()  # (B, Q, T_max)
        boxes = outputs.pred_boxes.float().cpu().numpy()  # (B, Q, 4) cx, cy, w, h normalised
        pos = self._positive_map  # (C, T)
        t = pos.shape[1]
        weights = pos / pos.sum(axis=1, keepdims=True)
        classes = np.asarray(self.caption.classes, dtype=object)
        out = []
        for cam, p, b, (h, w) in zip(batch, probs, boxes, sizes):
            p = p[:, :t]  # (Q, T)
            class_score = p @ weights.T  # (Q, C) mean over each name's tokens
            best_token = np.where(pos[None], p[:, None, :], 0.0).max(axis=2)  # (Q, C)
            label = class_score.argmax(axis=1)
            q = np.arange(len(label))
            score = class_score[q, label]
            keep = (score > self.cfg.box_threshold) & (best_token[q, label] > self.cfg.text_threshold)
            xyxy = np.concatenate([b[:, :2] - b[:, 2:] / 2, b[:, :2] + b[:, 2:] / 2], axis=1) * [w, h, w, h]
            out.append(Detections2D.for_camera(cam.name, xyxy[keep], score[keep], classes[label[keep]]))
        return out


def metadata(cfg: HFConfig) -> dict[str, str]:
    path, model_type, hf_config = resolve_model(cfg)
    return {
        "detector": f"hf:{model_type}",
        "simulated": "false",
        "model_path": str(path),
        "model_version": model_version(path),
        "transformers_version": str(hf_config.get("transformers_version", "")),
    }


def _build(section, classes: tuple[str, ...], config) -> HFDetector:
    return HFDetector(section.hf, classes, config.classes.vocabulary_obj())


def external_inputs(section) -> list[str]:
    """The model folder."""
    return [section.hf.model_path] if section.hf.model_path else []


def resources(section) -> dict[str, float]:
    """A GPU worker unless ``detect2d.hf.device`` is the CPU."""
    from labelfactory.models.device import gpu_resources

    return gpu_resources(section.hf.device)


BACKEND = Backend("hf", _build, lambda section: metadata(section.hf), HFConfig, external_inputs, resources,
                  moved_keys=("prompt_templates", "caption_template", "prompt_names"))
