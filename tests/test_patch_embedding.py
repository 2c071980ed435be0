"""server.engine.patch_embedding: both forms of the patch embedding against a float64 reference."""
import pytest
import torch

from server.engine.patch_embedding import LIMB, PatchEmbedding, int8_limbs


def _weights(width: int, patch: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    k = patch * patch * 3
    # the scale of a CLIP patch matrix with /255 and the normalisation folded in
    return torch.randn(width, k, generator=g) * 0.02 / (255 * 0.27), torch.randn(width, generator=g)


def _reference(images: torch.Tensor, w: torch.Tensor, b: torch.Tensor, patch: int) -> torch.Tensor:
    n, h, wd, _ = images.shape
    x = images.view(n, h // patch, patch, wd // patch, patch, 3).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(n, -1, w.shape[1]).double() @ w.double().t() + b.double()


def test_int8_limbs_fit_int8_and_rebuild_the_matrix_to_float32_precision():
    w, _ = _weights(64, 32)
    w[3, 5] = 0.0          # a zero, a column's extreme, and residuals at the edge of a limb
    w[7] = 0.0
    limbs, s = int8_limbs(w)
    assert limbs.dtype == torch.int8 and limbs.shape == (3 * 64, w.shape[1])
    assert limbs.abs().max().item() <= 127
    rebuilt = sum(limbs[i * 64:(i + 1) * 64].double() / LIMB ** i for i in range(3)) * s[:, None]
    colmax = w.double().abs().amax(dim=1).clamp_min(1e-30)
    assert ((rebuilt - w.double()).abs().amax(dim=1) / colmax).max().item() < 2.0 ** -22


@pytest.mark.parametrize("patch,width,size", [(32, 128, 128), (16, 96, 64)])
def test_both_forms_match_float64(patch, width, size):
    w, b = _weights(width, patch, seed=patch)
    pe = PatchEmbedding(w, b, patch, size, torch.float32)
    images = torch.randint(0, 256, (6, size, size, 3), dtype=torch.uint8)
    ref = _reference(images, w, b, patch)
    scale = ref.abs().max().item()
    if pe._int8 is None:  # the timing chose float here; the int8 form must still be exact
        pe._int8 = pe._build_int8(w, b)
    assert pe._int8 is not None, "int8 matmul missing on this build"
    for form in ("int8", "float"):
        out = pe.embed(images.clone(), form)
        assert out.dtype == torch.float32 and out.shape == ref.shape
        assert (out.double() - ref).abs().max().item() < 2e-6 * scale, form
    # the int8 form works on a copy of the pixels, never on the caller's frames
    before = images.clone()
    pe.embed(images, "int8")
    assert torch.equal(images, before)


def test_bfloat16_serving_uses_the_float_form():
    w, b = _weights(32, 16)
    pe = PatchEmbedding(w, b, 16, 64, torch.bfloat16)
    assert pe.form == "float" and pe._int8 is None
    out = pe(torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8))
    assert out.dtype == torch.bfloat16 and out.shape == (2, 16, 32)
