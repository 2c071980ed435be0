"""The adapter file: one .safetensors holding an adapter's tensors and its JSON metadata.

Metadata (under the safetensors metadata key "tail"):
  format "tail-adapter", format_version 1, adapter_id, kinds, config (AdapterConfig),
  targets (site names), suite, tasks [{"name", "instruction"}], base_fingerprint,
  base_config (PolicyConfig), training, metrics, created, num_parameters.
Writers write NAME.safetensors.tmp and rename it; readers ignore every other suffix.
"""
from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import torch

from adapters.adapter_set import AdapterSet, adapter_tensor_shapes, tower_shapes
from adapters.config import AdapterConfig
from policy.config import PolicyConfig
from policy.safetensors_io import (FileFormatError, check_format, non_finite, parse_header, read_tail_file,
                                  save_file)

FORMAT = "tail-adapter"
FORMAT_VERSION = 1
SUFFIX = ".safetensors"


class AdapterFileError(FileFormatError):
    pass


def adapter_id_of(path: str | Path) -> str:
    """The id an adapter file is served and reported under: its file name without SUFFIX."""
    return Path(path).name.removesuffix(SUFFIX)


def expected_tensor_shapes(policy_cfg: PolicyConfig, cfg: AdapterConfig) -> dict[str, tuple[int, ...]]:
    shapes = dict(adapter_tensor_shapes(policy_cfg, cfg))
    if cfg.train_fusion_head:
        from policy.model import FiLMFusion, GMMHead
        with torch.device("meta"):   # shapes only: a config cannot make this allocate memory
            modules = (("fusion", FiLMFusion(policy_cfg)), ("head", GMMHead(policy_cfg)))
        for prefix, mod in modules:
            shapes.update({f"{prefix}.{k}": tuple(v.shape) for k, v in mod.named_parameters()})
    return shapes


def save_adapter(path: str | Path, adapter: AdapterSet, base_fingerprint: str, *, adapter_id: str | None = None,
                 suite: str = "", tasks: list[dict] | None = None, training: dict | None = None,
                 metrics: dict | None = None) -> int:
    """Atomically write `adapter` to path (NAME.safetensors). Returns the file size in bytes."""
    path = Path(path)
    if not path.name.endswith(SUFFIX):
        raise AdapterFileError(f"{path.name}: adapter files must end in {SUFFIX}")
    tensors = {k: v.detach().float() for k, v in adapter.named_tensors().items()}
    meta = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "adapter_id": adapter_id or adapter_id_of(path),
        "kinds": list(adapter.cfg.kinds), "config": adapter.cfg.to_dict(),
        "targets": sorted({n.rsplit(".", 2)[0] for n in adapter.names}),
        "suite": suite, "tasks": tasks or [],
        "base_fingerprint": base_fingerprint, "base_config": adapter.policy_cfg.to_dict(),
        "training": training or {}, "metrics": metrics or {},
        "num_parameters": adapter.num_trainable(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    return save_file(path, tensors, meta)


def load_adapter(path: str | Path, base_fingerprint: str | None = None,
                 policy_cfg: PolicyConfig | None = None,
                 data: bytes | None = None) -> tuple[dict[str, torch.Tensor], dict]:
    """-> (tensors, metadata). Raises AdapterFileError with a one-line reason on any problem.

    policy_cfg: the base being served; shapes are checked against it (not against the
    config the file declares), and a file declaring another config is refused.
    data: the file's bytes, when the caller has read them (path then only names the file)."""
    name = Path(path).name
    tensors, meta = read_tail_file(Path(path), FORMAT, FORMAT_VERSION, "adapter file", AdapterFileError, data)
    check_layout(name, {k: tuple(t.shape) for k, t in tensors.items()}, meta, base_fingerprint, policy_cfg)
    bad = non_finite(tensors)
    if bad:
        raise AdapterFileError(f"{name}: tensor {bad} holds NaN or inf")
    return tensors, meta


def inspect_adapter(name: str, head: bytes, file_size: int, base_fingerprint: str | None = None,
                    policy_cfg: PolicyConfig | None = None) -> dict:
    """Every check of load_adapter that the header alone allows (format, fingerprint, config,
    tensor names and shapes, byte ranges against the file's size), from the file's first
    8 + N bytes `head`; -> the metadata. Not checked: the values (NaN/inf), read at load."""
    try:
        shapes, meta = parse_header(head, name, file_size)
    except FileFormatError as exc:
        raise AdapterFileError(str(exc)) from None
    check_format(meta, name, FORMAT, FORMAT_VERSION, "adapter file", AdapterFileError)
    check_layout(name, {k: shape for k, (_, shape) in shapes.items()}, meta, base_fingerprint, policy_cfg)
    return meta


def check_layout(name: str, shapes: dict[str, tuple[int, ...]], meta: dict, base_fingerprint: str | None,
                 policy_cfg: PolicyConfig | None) -> None:
    """The base fingerprint, the declared configs and every tensor's name and shape."""
    if base_fingerprint is not None and meta.get("base_fingerprint") != base_fingerprint:
        found = str(meta.get("base_fingerprint"))[:64]
        raise AdapterFileError(f"{name}: trained for base {found!r}, this base is {base_fingerprint!r}")
    try:
        cfg_key = json.dumps(meta["config"], sort_keys=True)
        base_key = json.dumps(meta["base_config"], sort_keys=True)
        declared = _policy_config(base_key)
    except (KeyError, TypeError, ValueError) as exc:
        raise AdapterFileError(f"{name}: bad adapter config in metadata ({_line(exc)})") from None
    if policy_cfg is not None and declared != policy_cfg:
        diff = [k for k, v in policy_cfg.to_dict().items() if declared.to_dict().get(k) != v]
        raise AdapterFileError(f"{name}: made for a base with another config ({', '.join(diff[:4])} differ) "
                               f"than the one served")
    expected = _expected_shapes(name, base_key, cfg_key)   # the declared config is the served one by now
    missing, extra = sorted(set(expected) - set(shapes)), sorted(set(shapes) - set(expected))
    if missing:
        raise AdapterFileError(f"{name}: {len(missing)} tensors missing (first: {missing[0]})")
    if extra:
        raise AdapterFileError(f"{name}: {len(extra)} unexpected tensors (first: {extra[0]})")
    for k, shape in expected.items():
        if tuple(shapes[k]) != tuple(shape):
            raise AdapterFileError(f"{name}: tensor {k} has shape {tuple(shapes[k])}, expected {tuple(shape)}")


@functools.lru_cache(maxsize=64)
def _policy_config(base_key: str) -> PolicyConfig:
    return PolicyConfig.from_dict(json.loads(base_key))


# Laying out a config's shapes builds modules (on the meta device): a folder of many files
# shares a handful of configs, so each is laid out once. Keyed by the configs' JSON.
@functools.lru_cache(maxsize=64)
def _layout(policy_key: str, cfg_key: str) -> tuple[dict[str, tuple[int, ...]] | None, str]:
    """-> (expected shapes, '') or (None, the reason they cannot be laid out)."""
    policy_cfg = PolicyConfig.from_dict(json.loads(policy_key))
    try:
        cfg = AdapterConfig.from_dict(json.loads(cfg_key))
    except (KeyError, TypeError, ValueError) as exc:
        return None, f"bad adapter config in metadata ({_line(exc)})"
    try:
        expected = expected_tensor_shapes(policy_cfg, cfg)
    except Exception as exc:  # a config the adapter kinds cannot lay out on this base
        return None, f"adapter config does not fit the base ({type(exc).__name__}: {_line(exc)})"
    return expected, _oversized(expected, policy_cfg)


def _expected_shapes(name: str, policy_key: str, cfg_key: str) -> dict[str, tuple[int, ...]]:
    expected, reason = _layout(policy_key, cfg_key)
    if reason:
        raise AdapterFileError(f"{name}: {reason}")
    return expected


def _oversized(expected: dict[str, tuple[int, ...]], policy_cfg: PolicyConfig) -> str:
    """No adapter dimension (rank, prefix tokens, bottleneck) beyond 4x the base's widest layer:
    serving expands them (prefix keys/values are tokens x 2 widths), so a small file with an
    absurd hyperparameter would make the server allocate without bound. -> the reason, or ''."""
    limit = 4 * max(width for _, width in tower_shapes(policy_cfg).values())
    for k, shape in expected.items():
        if not k.startswith(("fusion.", "head.")) and shape and max(shape) > limit:
            return (f"tensor {k} would have shape {tuple(shape)}, a dimension over "
                    f"{limit} (4x the base's widest layer): not an adapter for this base")
    return ""


def _line(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:160]
