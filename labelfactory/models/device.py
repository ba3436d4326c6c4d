"""Where a torch stage runs and at which precision.

* ``device``: ``"auto"`` (CUDA when torch sees a GPU, else the CPU), ``"cpu"``, ``"cuda"`` or
  ``"cuda:N"``. :func:`resolve_device` turns it into a :class:`torch.device`; asking for CUDA
  where torch sees none is a :class:`~labelfactory.errors.ConfigError` naming the key.
* ``precision``: ``"fp32"`` (the default: results as pinned by the tests), or ``"bf16"`` /
  ``"fp16"`` autocast of the forward pass and loss (:func:`autocast`); the optimizer step and the
  decoding stay float32/float64.
* ``threads``: the intra-op CPU thread count of the stage's torch work (1), fixed whatever the
  host has, since results depend on it (:mod:`labelfactory.models.threads`).

:class:`TorchSection` is the base of the torch stages' config sections: it adds the three keys.
Each is left out of the section's dump while it has its default, so configs that do not set them
keep their cache keys; ``device`` is placement (like ``run.workers``), ``precision`` and
``threads`` result choices, and each enters the cache key once set. :func:`gpu_resources` is the
dask resource a section asks for: ``{"GPU": 1}`` (``ranks`` GPUs for a fit stage) unless its
device is ``"cpu"``.

:class:`FitSection` is the base of the fit stages' sections (teacher, student): it adds ``ranks``,
the data-parallel training processes (:mod:`labelfactory.models.distributed`; 1, one process, is
the default and is left out of the dump; another count changes the weights, so it enters the
cache key once set).
"""

from __future__ import annotations

import re
from contextlib import nullcontext
from typing import Any, Literal

import torch
from pydantic import Field, field_validator, model_serializer

from labelfactory.config import Section
from labelfactory.errors import ConfigError
from labelfactory.models.distributed import check_ranks

_DEVICE_RE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")
Precision = Literal["fp32", "bf16", "fp16"]
_AUTOCAST_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}
_DEFAULTS = {"device": "auto", "precision": "fp32", "threads": 1}


def check_device_name(name: str, where: str) -> str:
    """``name`` when it is ``auto``, ``cpu``, ``cuda`` or ``cuda:N``; else a :class:`ConfigError`."""
    if not isinstance(name, str) or not _DEVICE_RE.match(name):
        raise ConfigError(f"bad device {name!r}", where=where, fix='use "auto", "cpu", "cuda" or "cuda:N"')
    return name


def resolve_device(name: str, where: str = "device") -> torch.device:
    """The :class:`torch.device` of a device name; ``where`` names the config key in errors."""
    check_device_name(name, where)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device {name!r} asked for, but torch sees no CUDA GPU", where=where,
                              fix=f'set {where} = "cpu" (or "auto"), or run on a machine with a GPU and a CUDA build of torch')
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"device {name!r} asked for, but torch sees {torch.cuda.device_count()} GPU(s)", where=where,
                              fix=f'set {where} = "cuda" (the first visible GPU) or check CUDA_VISIBLE_DEVICES')
    return device


def autocast(device: torch.device, precision: Precision):
    """The autocast context of ``precision`` on ``device`` (no context for ``fp32``)."""
    if precision == "fp32":
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=_AUTOCAST_DTYPES[precision])


def gpu_resources(device: str, ranks: int = 1) -> dict[str, float]:
    """The dask worker resources a stage running on ``device`` asks for: a GPU per training rank."""
    return {} if device == "cpu" else {"GPU": ranks}


class TorchSection(Section):
    """A torch stage's section: ``device`` (see module doc; ``"auto"``), ``precision``
    (``"fp32"``) and ``threads`` (1), each left out of the dump at its default."""

    #: "auto" (CUDA when present), "cpu", "cuda" or "cuda:N".
    device: str = "auto"
    #: "fp32", or "bf16" / "fp16" autocast of the forward pass and loss.
    precision: Precision = "fp32"
    #: intra-op CPU threads of the stage's torch work; results depend on the count, not on the host.
    threads: int = Field(default=1, ge=1)

    @field_validator("device")
    @classmethod
    def _device(cls, name: str) -> str:
        if not _DEVICE_RE.match(name):
            raise ValueError(f'bad device {name!r}: use "auto", "cpu", "cuda" or "cuda:N"')
        return name

    @model_serializer(mode="wrap")
    def _dump(self, handler) -> dict[str, Any]:
        data = handler(self)
        for key, default in _DEFAULTS.items():
            if data.get(key) == default:
                data.pop(key)
        return data

    def torch_device(self, section: str) -> torch.device:
        """This section's device resolved (errors name ``<section>.device``)."""
        return resolve_device(self.device, f"{section}.device")


class FitSection(TorchSection):
    """A fit stage's section: :class:`TorchSection`'s keys plus ``ranks`` (1, left out of the dump at 1)."""

    #: data-parallel training processes (DDP): one per visible GPU on CUDA, gloo processes on the CPU, each on
    #: `threads` threads; every step trains on `ranks` batches, in 1/ranks of the steps (the weights depend on it).
    ranks: int = Field(default=1, ge=1, exclude_if=lambda v: v == 1)

    def fit_ranks(self, section: str) -> int:
        """``ranks`` checked against the device (errors name ``<section>.ranks``)."""
        return check_ranks(self.ranks, self.torch_device(section), f"{section}.ranks")

    def ranks_info(self) -> dict[str, int]:
        """The ``model.json`` record of ``ranks``: ``{"ranks": R}`` when trained over R > 1 processes."""
        return {"ranks": self.ranks} if self.ranks > 1 else {}
