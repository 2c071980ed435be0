"""The adapter file: one .safetensors holding an adapter's tensors and its JSON metadata.

Metadata (under the safetensors metadata key "tail"):
  format "tail-adapter", format_version 1, adapter_id, kinds, config (AdapterConfig),
  targets (site names), suite, tasks [{"name", "instruction"}], base_fingerprint,
  base_config (PolicyConfig), training, metrics, created, num_parameters, and
  content_sha256 (save_adapter; see `content_digest`).
Writers write NAME.safetensors.tmp and rename it; readers ignore every other suffix.
What a file declares must be what it holds: every tensor is used by its config (a site a
block of the base asks for), `kinds` and `targets` are the config's, and tensors the config
derives (LoRA's scale, alpha / r) hold exactly the derived value.
"""
from __future__ import annotations

import functools
import hashlib
import json
import re
import struct
import time
from pathlib import Path

import torch

from adapters.adapter_set import AdapterSet, adapter_tensor_shapes, tower_shapes
from adapters.base import get_kind
from adapters.config import AdapterConfig
from adapters.weights import MODULE_PREFIXES, split_name
from policy.config import PolicyConfig
from toolbox.files import atomic_write_bytes
from toolbox.safetensors_io import FileFormatError, check_format, non_finite, parse_header, read_tail_file
from safetensors.torch import save as st_save

FORMAT = "tail-adapter"
FORMAT_VERSION = 1
SUFFIX = ".safetensors"
DIGEST_KEY = "content_sha256"
MAX_HEADER_BYTES = 16 << 20   # a paper-preset adapter's header is ~0.1 MB; a longer one is not an adapter's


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
    tensors = {k: v.contiguous().cpu() for k, v in tensors.items()}
    # the tensor layout does not depend on the metadata: serialise once to digest it, then with the digest
    index, body = split_blob(st_save(tensors, metadata={"tail": json.dumps(meta, sort_keys=True)}))
    meta[DIGEST_KEY] = content_digest(index, meta, body)
    blob = st_save(tensors, metadata={"tail": json.dumps(meta, sort_keys=True)})
    # the reader's checks, values aside (a diverged run's NaN file is still written, and refused at load)
    load_adapter(path, base_fingerprint, adapter.policy_cfg, data=blob, finite=False)
    atomic_write_bytes(path, blob)
    return len(blob)


def split_blob(data: bytes) -> tuple[dict, memoryview]:
    """A safetensors file's bytes -> (its tensor index: name -> dtype, shape, data_offsets; the tensor data)."""
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    return {k: v for k, v in header.items() if k != "__metadata__"}, memoryview(data)[8 + n:]


def content_digest(index: dict, meta: dict, body) -> str:
    """SHA-256 over a file's tensor index, its TAIL metadata without DIGEST_KEY (canonical JSON)
    and its tensor data bytes: a file torn between two writes matches neither's digest."""
    head = json.dumps({"tensors": index, "meta": {k: v for k, v in meta.items() if k != DIGEST_KEY}},
                      sort_keys=True, separators=(",", ":"))
    h = hashlib.sha256(head.encode("utf-8"))
    h.update(b"\0")
    h.update(body)
    return h.hexdigest()


def check_file(name: str, data: bytes, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    """The content digest, when the file has one (save_adapter writes it): a torn file is refused."""
    want = meta.get(DIGEST_KEY)
    if want is None:
        return
    if not isinstance(want, str) or not re.fullmatch(r"[0-9a-f]{64}", want):
        raise AdapterFileError(f"{name}: bad {DIGEST_KEY} in metadata (64 hex digits expected)")
    index, body = split_blob(data)
    if content_digest(index, meta, body) != want:
        raise AdapterFileError(f"{name}: content does not match its {DIGEST_KEY} (torn or partly written: "
                               f"write the file again, as NAME.safetensors.tmp then rename)")


def load_adapter(path: str | Path, base_fingerprint: str | None = None,
                 policy_cfg: PolicyConfig | None = None,
                 data: bytes | None = None, finite: bool = True) -> tuple[dict[str, torch.Tensor], dict]:
    """-> (tensors, metadata). Raises AdapterFileError with a one-line reason on any problem.

    policy_cfg: the base being served; shapes are checked against it (not against the
    config the file declares), and a file declaring another config is refused.
    data: the file's bytes, when the caller has read them (path then only names the file).
    finite: refuse NaN/inf values (save_adapter checks all but this)."""
    name = Path(path).name
    if data is None:
        try:
            data = Path(path).read_bytes()
        except FileNotFoundError:
            raise AdapterFileError(f"{name}: no such file") from None
        except OSError as exc:
            raise AdapterFileError(f"{name}: cannot read ({exc.strerror})") from None
    tensors, meta = read_tail_file(Path(path), FORMAT, FORMAT_VERSION, "adapter file", AdapterFileError, data)
    check_layout(name, {k: tuple(t.shape) for k, t in tensors.items()}, meta, base_fingerprint, policy_cfg)
    check_derived(name, tensors, meta)
    bad = non_finite(tensors) if finite else None
    if bad:
        raise AdapterFileError(f"{name}: tensor {bad} holds NaN or inf")
    check_file(name, data, tensors, meta)
    return tensors, meta


def check_derived(name: str, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    """Tensors a kind derives from its config (`frozen`: LoRA's scale = alpha / r) must hold
    exactly that value: the config says what the adapter does, the file may not say otherwise."""
    cfg = _adapter_config(json.dumps(meta["config"], sort_keys=True))
    for k in sorted(tensors):
        if k.startswith(MODULE_PREFIXES):
            continue
        site, kind_name, param = split_name(k)
        kind = get_kind(kind_name)
        if param not in kind.frozen:
            continue
        t = tensors[k]
        want = torch.empty(tuple(t.shape), dtype=torch.float32)
        kind.init_tensor(param, want, cfg.kind_config(kind_name, site.split(".")[0]))
        if not torch.allclose(t.float(), want, rtol=1e-6, atol=0.0):
            got = float(t.float().reshape(-1)[0]) if t.numel() else None
            raise AdapterFileError(f"{name}: tensor {k} holds {got}, its config gives {float(want.reshape(-1)[0])}"
                                   f" (a derived value: it must equal what the config implies)")


def inspect_adapter(name: str, head: bytes, file_size: int, base_fingerprint: str | None = None,
                    policy_cfg: PolicyConfig | None = None) -> dict:
    """Every check of load_adapter that the header alone allows (format, fingerprint, config,
    tensor names and shapes, byte ranges against the file's size), from the file's first
    8 + N bytes `head`; -> the metadata. Not checked: the values (NaN/inf), read at load."""
    try:
        if len(head) >= 8 and struct.unpack("<Q", head[:8])[0] > MAX_HEADER_BYTES:
            raise FileFormatError(f"{name}: not an adapter file (header longer than {MAX_HEADER_BYTES >> 20} MiB)")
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
    cfg = _adapter_config(cfg_key)
    if meta.get("kinds") != list(cfg.kinds):
        raise AdapterFileError(f"{name}: metadata kinds {_short(meta.get('kinds'))} are not its config's "
                               f"{list(cfg.kinds)}")
    targets = sorted({k.rsplit(".", 2)[0] for k in expected if not k.startswith(MODULE_PREFIXES)})
    if meta.get("targets") != targets:
        raise AdapterFileError(f"{name}: metadata targets {_short(meta.get('targets'))} are not the sites its "
                               f"config adapts ({len(targets)} sites, first {targets[:1]})")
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


@functools.lru_cache(maxsize=64)
def _adapter_config(cfg_key: str) -> AdapterConfig:
    return AdapterConfig.from_dict(json.loads(cfg_key))   # called once _layout has parsed it


def _short(value) -> str:
    return json.dumps(value)[:80]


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
    return expected, _unused(expected, cfg, policy_cfg) or _oversized(expected, policy_cfg)


def _unused(expected: dict[str, tuple[int, ...]], cfg: AdapterConfig, policy_cfg: PolicyConfig) -> str:
    """Every tensor at a site a block of the base asks for, and every kind with one: a tensor
    anywhere else would be stored and served but never applied. -> the reason, or ''."""
    towers = tower_shapes(policy_cfg)
    points = {"q", "v", "attn_out", "ffn_out", "attn"}
    used = set()
    for k in expected:
        if k.startswith(MODULE_PREFIXES):
            continue
        site, kind, _ = split_name(k)
        tower, layer, point = site.split(".")
        n_layers = towers.get(tower, (0, 0))[0]
        if not (layer.isdigit() and int(layer) < n_layers and point in points):
            return (f"tensor {k} is at no site of this base ({tower} has layers 0-{n_layers - 1}): "
                    f"it would never be applied")
        used.add(kind)
    missing = [k for k in cfg.kinds if k not in used]
    if missing:
        return (f"adapter kind {missing[0]} has no site on this base (its layers or towers exist nowhere here): "
                f"it would never be applied")
    return ""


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
