import json
import struct

import pytest
import torch
from safetensors.torch import save_file as raw_save

from adapters import AdapterConfig, AdapterSet, AdapterWeights
from adapters.file import DIGEST_KEY, AdapterFileError, load_adapter, save_adapter
from policy.checkpoint import fingerprint
from toolbox.safetensors_io import save_file
from tests.policy_fixtures import tiny_batch, tiny_model


@pytest.fixture()
def saved(tmp_path):
    m = tiny_model()
    fp = fingerprint(m)
    torch.manual_seed(0)
    aset = AdapterSet(m, AdapterConfig.from_method("lora+prefix+bottleneck"))
    with torch.no_grad():
        for p in aset.trainable_parameters():
            p.add_(torch.randn_like(p) * 0.05)
    path = tmp_path / "spatial.safetensors"
    save_adapter(path, aset, fp, suite="spatial", tasks=[{"name": "t0", "instruction": "put the bowl on the plate"}],
                 training={"epochs": 1}, metrics={"val_loss": 1.0})
    return m, fp, aset, path


def _rewrite(path, out, tensors=None, meta=None):
    """A file edited by a writer that keeps the metadata but computes no digest (unsigned)."""
    t, m = load_adapter(path)
    m = {k: v for k, v in m.items() if k != DIGEST_KEY}
    save_file(out, tensors(t) if tensors else t, meta(m) if meta else m)
    return out


def test_save_load_same_outputs(saved):
    m, fp, aset, path = saved
    tensors, meta = load_adapter(path, base_fingerprint=fp)
    assert meta["suite"] == "spatial" and meta["kinds"] == ["lora", "prefix", "bottleneck"]
    assert meta["base_fingerprint"] == fp and meta["tasks"][0]["instruction"]
    assert set(meta) >= {"format", "format_version", "config", "targets", "training", "metrics", "created"}
    b = tiny_batch(m)
    with torch.no_grad():
        assert torch.equal(m(b, adapter=aset.weights()).means, m(b, adapter=AdapterWeights.from_tensors(tensors)).means)
    assert not list(path.parent.glob("*.tmp"))


def test_rejects_truncated(saved, tmp_path):
    *_, path = saved
    data = path.read_bytes()
    for cut in (4, 100, len(data) - 10):
        bad = tmp_path / f"cut{cut}.safetensors"
        bad.write_bytes(data[:cut])
        with pytest.raises(AdapterFileError, match="truncated"):
            load_adapter(bad)


def test_rejects_garbage_and_foreign_files(saved, tmp_path):
    *_, path = saved
    (tmp_path / "junk.safetensors").write_bytes(struct.pack("<Q", 12) + b"not json at all")
    with pytest.raises(AdapterFileError, match="not a safetensors file|truncated"):
        load_adapter(tmp_path / "junk.safetensors")
    raw_save({"w": torch.zeros(3)}, str(tmp_path / "foreign.safetensors"))
    with pytest.raises(AdapterFileError, match="foreign"):
        load_adapter(tmp_path / "foreign.safetensors")


def test_rejects_wrong_format_version(saved, tmp_path):
    *_, path = saved
    bad = _rewrite(path, tmp_path / "v9.safetensors", meta=lambda m: {**m, "format_version": 9})
    with pytest.raises(AdapterFileError, match="format version 9"):
        load_adapter(bad)
    base = _rewrite(path, tmp_path / "base.safetensors", meta=lambda m: {**m, "format": "tail-base"})
    with pytest.raises(AdapterFileError, match="not a TAIL adapter"):
        load_adapter(base)


def test_rejects_foreign_fingerprint(saved):
    *_, path = saved
    with pytest.raises(AdapterFileError, match="trained for base"):
        load_adapter(path, base_fingerprint="0123456789abcdef")


def test_rejects_missing_extra_and_misshapen_tensors(saved, tmp_path):
    *_, path = saved
    first = sorted(load_adapter(path)[0])[0]
    missing = _rewrite(path, tmp_path / "missing.safetensors", tensors=lambda t: {k: v for k, v in t.items() if k != first})
    with pytest.raises(AdapterFileError, match="missing"):
        load_adapter(missing)
    extra = _rewrite(path, tmp_path / "extra.safetensors", tensors=lambda t: {**t, "vision.0.q.lora.C": torch.zeros(2)})
    with pytest.raises(AdapterFileError, match="unexpected"):
        load_adapter(extra)
    shaped = _rewrite(path, tmp_path / "shape.safetensors",
                      tensors=lambda t: {**t, "vision.0.q.lora.A": torch.zeros(5, 5)})
    with pytest.raises(AdapterFileError, match="shape"):
        load_adapter(shaped)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_rejects_non_finite(saved, tmp_path, bad):
    *_, path = saved

    def poison(t):
        t = dict(t)
        t["head.out.bias"] = t["head.out.bias"].clone()
        t["head.out.bias"][0] = bad
        return t

    with pytest.raises(AdapterFileError, match="NaN or inf") as info:
        load_adapter(_rewrite(path, tmp_path / "nan.safetensors", tensors=poison))
    assert "head.out.bias" in str(info.value)


def test_accepts_huge_finite_values(saved, tmp_path):
    """Values near float32's largest are finite: the check must not take their sum for inf."""
    *_, path = saved

    def huge(t):
        t = dict(t)
        t["head.out.bias"] = torch.full_like(t["head.out.bias"], 3.0e38)
        return t

    load_adapter(_rewrite(path, tmp_path / "huge.safetensors", tensors=huge))


def test_errors_are_one_line(saved, tmp_path):
    *_, path = saved
    (tmp_path / "x.safetensors").write_bytes(path.read_bytes()[:50])
    with pytest.raises(AdapterFileError) as info:
        load_adapter(tmp_path / "x.safetensors")
    assert "\n" not in str(info.value) and "x.safetensors" in str(info.value)


def test_metadata_is_plain_json(saved):
    *_, path = saved
    n = struct.unpack("<Q", path.read_bytes()[:8])[0]
    header = json.loads(path.read_bytes()[8:8 + n])
    json.loads(header["__metadata__"]["tail"])  # no pickle, no code: JSON all the way down


# -- what a file declares must be what it holds ------------------------------------------------
def _lora_file(tmp_path, name="l.safetensors", cfg=None):
    m = tiny_model()
    fp = fingerprint(m)
    aset = AdapterSet(m, cfg or AdapterConfig.from_method("lora"))
    path = tmp_path / name
    save_adapter(path, aset, fp)
    return m, fp, path


@pytest.mark.parametrize("layers", [(-1,), (-9,), (0, 0)])
def test_bottleneck_layers_that_name_no_site_cannot_be_written(tmp_path, layers):
    from adapters.bottleneck import BottleneckConfig

    with pytest.raises(ValueError, match="bottleneck layers"):
        AdapterConfig(kinds=("bottleneck",), bottleneck=BottleneckConfig(layers=layers))


@pytest.mark.parametrize("layer", [-1, -9])
def test_bottleneck_file_with_a_negative_layer_is_refused(tmp_path, layer):
    """The file the old writer made: its tensors at vision.-1.* were served, never applied."""
    from adapters.bottleneck import BottleneckConfig

    m, fp, path = _lora_file(tmp_path, cfg=AdapterConfig(kinds=("bottleneck",), bottleneck=BottleneckConfig(layers=(1,))))

    def neg(name):
        parts = name.split(".")
        return ".".join([parts[0], str(layer), *parts[2:]]) if parts[0] in ("vision", "text", "decoder") else name

    def meta(mm):
        mm["config"]["bottleneck"]["layers"] = [layer]
        mm["targets"] = sorted({neg(t) for t in mm["targets"]})
        return mm

    bad = _rewrite(path, tmp_path / "neg.safetensors", tensors=lambda t: {neg(k): v for k, v in t.items()}, meta=meta)
    with pytest.raises(AdapterFileError, match="bottleneck layers must be layer indices >= 0") as info:
        load_adapter(bad, policy_cfg=m.cfg)
    assert "\n" not in str(info.value)


def test_kind_with_no_site_on_the_base_is_refused(tmp_path):
    from adapters.bottleneck import BottleneckConfig

    m = tiny_model()
    aset = AdapterSet(m, AdapterConfig(kinds=("lora", "bottleneck"), bottleneck=BottleneckConfig(layers=(99,))))
    with pytest.raises(AdapterFileError, match="bottleneck has no site on this base"):
        save_adapter(tmp_path / "far.safetensors", aset, fingerprint(m))   # refused by the writer too
    assert not (tmp_path / "far.safetensors").exists()


def test_derived_scale_must_equal_alpha_over_r(tmp_path):
    m, fp, path = _lora_file(tmp_path)
    tensors, _ = load_adapter(path)
    assert float(tensors["vision.0.q.lora.scale"]) == 1.0
    bad = _rewrite(path, tmp_path / "s.safetensors",
                   tensors=lambda t: {**t, "vision.0.q.lora.scale": torch.tensor(50.0)})
    with pytest.raises(AdapterFileError, match=r"vision.0.q.lora.scale holds 50.0, its config gives 1.0"):
        load_adapter(bad, fp, policy_cfg=m.cfg)


def test_metadata_targets_and_kinds_must_be_the_configs(tmp_path):
    m, fp, path = _lora_file(tmp_path)
    far = _rewrite(path, tmp_path / "t.safetensors", meta=lambda mm: {**mm, "targets": ["vision.99.q"]})
    with pytest.raises(AdapterFileError, match="metadata targets"):
        load_adapter(far, fp, policy_cfg=m.cfg)
    kinds = _rewrite(path, tmp_path / "k.safetensors", meta=lambda mm: {**mm, "kinds": ["prefix"]})
    with pytest.raises(AdapterFileError, match=r"metadata kinds \[\"prefix\"\] are not its config's \['lora'\]"):
        load_adapter(kinds, fp, policy_cfg=m.cfg)


# -- the content digest: a torn file is never taken for an adapter -------------------------------
def test_digest_refuses_torn_flipped_and_edited_files(tmp_path):
    m, fp, old = _lora_file(tmp_path, "old.safetensors")
    torch.manual_seed(5)
    aset = AdapterSet(m, AdapterConfig.from_method("lora"))
    with torch.no_grad():
        for p in aset.trainable_parameters():
            p.add_(torch.randn_like(p))
    new = tmp_path / "new.safetensors"
    save_adapter(new, aset, fp)
    a, b = old.read_bytes(), new.read_bytes()
    assert len(a) == len(b) and load_adapter(new, fp, m.cfg)[1][DIGEST_KEY]
    for cut in (len(a) // 4, len(a) // 2, len(a) - 100):
        torn = tmp_path / "torn.safetensors"
        torn.write_bytes(b[:cut] + a[cut:])          # an in-place overwrite caught half way
        with pytest.raises(AdapterFileError, match="content does not match"):
            load_adapter(torn, fp, m.cfg)
    flipped = bytearray(b)
    flipped[len(b) // 2] ^= 0x01                      # one bit of a value: still finite, still the shapes
    (tmp_path / "flip.safetensors").write_bytes(bytes(flipped))
    with pytest.raises(AdapterFileError, match="content does not match"):
        load_adapter(tmp_path / "flip.safetensors", fp, m.cfg)
    t, meta = load_adapter(new)
    save_file(tmp_path / "edit.safetensors", t, {**meta, "suite": "other"})   # metadata edited, digest kept
    with pytest.raises(AdapterFileError, match="content does not match"):
        load_adapter(tmp_path / "edit.safetensors", fp, m.cfg)
