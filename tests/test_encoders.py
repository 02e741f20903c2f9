"""The point-cloud encoder's exact max-pool subset (training) against the plain max-pool, and the
spheres crop that masks points out of it."""

from __future__ import annotations

import pytest
import torch

from lerobot_geodiff.encoders import POINT_COORD_LIMIT, HashedTextEmbedding, PointCloudEncoder, crop_to_spheres


def _pair(seed: int = 0, dims=(64, 128, 256)) -> tuple[PointCloudEncoder, PointCloudEncoder]:
    torch.manual_seed(seed)
    subset = PointCloudEncoder(dims, 32).double()
    plain = PointCloudEncoder(dims, 32).double()
    plain.load_state_dict(subset.state_dict())
    plain.max_pool_subset = False
    return subset, plain


def _loss_and_grads(encoder: PointCloudEncoder, cloud: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    encoder.zero_grad()
    target = torch.linspace(-1, 1, 32, dtype=cloud.dtype)
    loss = ((encoder(cloud) - target) ** 2).sum()
    loss.backward()
    return loss.detach(), [p.grad.clone() for p in encoder.parameters()]


def _crafted_cloud() -> torch.Tensor:
    """(B=3, k=2, P=64, 3): a table grid, a block, duplicated points (exact ties in the max-pool),
    non-finite points, a huge finite outlier and one cloud with no finite point."""
    g = torch.Generator().manual_seed(1)
    xs = torch.linspace(-1, 1, 8, dtype=torch.float64)
    table = torch.stack(torch.meshgrid(xs, xs, indexing="ij"), dim=-1).reshape(-1, 2)
    table = torch.cat([table, torch.full((64, 1), -0.9, dtype=torch.float64)], dim=-1)
    cloud = table.expand(3, 2, 64, 3).clone()
    cloud[:, :, :16] = 0.2 + 0.05 * torch.rand(3, 2, 16, 3, generator=g, dtype=torch.float64)  # the block
    cloud[0, 0, 20:24] = cloud[0, 0, 3]  # four copies of one block point
    cloud[1, 0, 30] = torch.tensor([float("nan"), 0.0, 0.0], dtype=torch.float64)
    cloud[1, 1, 31, 2] = float("inf")
    cloud[2, 0, 5] = torch.tensor([1e7, -1e7, 3.0], dtype=torch.float64)
    cloud[2, 1] = float("nan")
    return cloud


def test_subset_equals_the_plain_max_pool_in_loss_and_gradients():
    subset, plain = _pair()
    cloud = _crafted_cloud()
    loss, grads = _loss_and_grads(subset, cloud)
    loss_ref, grads_ref = _loss_and_grads(plain, cloud)
    assert torch.allclose(loss, loss_ref, rtol=1e-12, atol=0)
    for grad, ref in zip(grads, grads_ref, strict=True):
        assert torch.allclose(grad, ref, rtol=1e-9, atol=1e-12)
    # Fewer points than channels: every point can win, the subset is the whole cloud.
    few = _crafted_cloud()[:, :, :5]
    assert torch.allclose(_loss_and_grads(subset, few)[0], _loss_and_grads(plain, few)[0], rtol=1e-12)


def test_subset_recomputes_only_the_winners():
    subset, _ = _pair(dims=(8, 16))
    seen: list[int] = []
    hook = subset.point_mlp[0].register_forward_hook(lambda m, i, o: seen.append(i[0].shape[-2]) if torch.is_grad_enabled() else None)
    cloud = torch.rand(2, 1, 200, 3, dtype=torch.float64)
    subset(cloud).sum().backward()
    hook.remove()
    # 16 channels: at most 16 winners per cloud are run again with autograd, not 200 points.
    assert len(seen) == 1 and seen[0] <= 16


def test_subset_is_used_only_when_training():
    subset, plain = _pair(dims=(8, 16))
    cloud = torch.rand(2, 2, 50, 3, dtype=torch.float64)
    with torch.no_grad():
        assert torch.equal(subset(cloud), plain(cloud))
    subset.requires_grad_(False)
    assert torch.equal(subset(cloud), plain(cloud))


def test_float32_subset_matches_to_float_rounding():
    torch.manual_seed(0)
    encoder = PointCloudEncoder((64, 128, 256), 64)
    cloud = torch.rand(8, 2, 512, 3) * 2 - 1
    out = encoder(cloud)
    with torch.no_grad():
        ref = encoder(cloud)
    assert torch.allclose(out, ref, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_large_finite_points_do_not_overflow_in_half_precision(dtype):
    torch.manual_seed(0)
    encoder = PointCloudEncoder((8, 16), 4)
    cloud = torch.rand(1, 1, 10, 3)
    cloud[0, 0, 0] = torch.tensor([6e4, -6e4, 3e38])  # finite in fp32; the first two finite in fp16 too
    with torch.autocast("cpu", dtype=dtype):
        out, valid = encoder.encode(cloud)
    assert valid.all() and torch.isfinite(out).all()
    half = PointCloudEncoder((8, 16), 4).to(dtype)
    out, valid = half.encode(torch.tensor([[[6e4, -6e4, 1.0], [0.1, 0.2, 0.3]]], dtype=dtype))
    assert valid.all() and torch.isfinite(out).all()
    assert POINT_COORD_LIMIT * 3 * 10 < torch.finfo(torch.float16).max


def test_text_embedding_inputs_made_under_inference_mode_train_later():
    emb = HashedTextEmbedding(64, 8)
    with torch.inference_mode():
        emb(["pick the block", "place it"])
    emb(["pick the block", "place it"]).sum().backward()  # the cached ids are normal tensors
    assert emb.embedding.weight.grad is not None
    assert torch.equal(emb(["pick the block"]), emb.embedding(torch.tensor(emb._bucket_ids("pick the block")).unsqueeze(0)))


def test_chunked_inference_equals_one_pass():
    """Without autograd the MLP runs on POINT_CHUNK points at a time; the embedding is unchanged."""
    from lerobot_geodiff.encoders import POINT_CHUNK

    torch.manual_seed(0)
    encoder = PointCloudEncoder((16, 32), 8).double()
    cloud = torch.rand(5, 4, 512, 3, dtype=torch.float64)  # 20 clouds: several chunks
    assert 20 * 512 > 2 * POINT_CHUNK
    with torch.no_grad():
        chunked = encoder(cloud)
        reference = encoder.projection(encoder.point_mlp(cloud).max(dim=-2).values)
    assert torch.allclose(chunked, reference, rtol=1e-12, atol=1e-12)


def test_accelerator_branch_equals_the_cpu_branch(monkeypatch):
    """Off the CPU the encoder reads nothing on the host (the subset is min(P, C) points, non-finite
    points masked unconditionally): run that branch on the CPU by declaring host reads costly."""
    from lerobot_geodiff import encoders

    subset, plain = _pair(dims=(16, 32))
    cloud = _crafted_cloud()
    expected_loss, expected_grads = _loss_and_grads(plain, cloud)
    monkeypatch.setattr(encoders, "host_reads_are_free", lambda device: False)
    loss, grads = _loss_and_grads(subset, cloud)
    assert torch.allclose(loss, expected_loss, rtol=1e-12)
    for grad, ref in zip(grads, expected_grads, strict=True):
        assert torch.allclose(grad, ref, rtol=1e-9, atol=1e-12)
    finite = torch.rand(2, 1, 40, 3, dtype=torch.float64)
    with torch.no_grad():
        assert torch.allclose(subset(finite), plain(finite), rtol=1e-12)


def test_encoder_runs_on_the_meta_device():
    encoder = PointCloudEncoder((8, 16), 4).to("meta")
    out, valid = encoder.encode(torch.empty(2, 2, 30, 3, device="meta"))
    assert out.device.type == "meta" and out.shape == (2, 2, 4) and valid.shape == (2, 2, 30)
    out.sum().backward()  # the training branch, no host read


def test_crop_keeps_the_points_within_the_radius_of_any_centre():
    """Analytic: points on the x axis, centres at x = 0 and x = 1 (one cloud's second centre NaN)."""
    xs = torch.tensor([-0.2, 0.05, 0.09, 0.5, 0.95, 1.3, float("nan")])
    points = torch.stack([xs, torch.zeros(7), torch.zeros(7)], dim=-1).expand(2, 7, 3).clone()
    centres = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [[0.0, 0.0, 0.0], [float("nan")] * 3]])
    kept = torch.isfinite(crop_to_spheres(points, centres, 0.1)).all(dim=-1)
    assert kept.tolist() == [[False, True, True, False, True, False, False],
                             [False, True, True, False, False, False, False]]
    assert torch.equal(crop_to_spheres(points, centres, 0.1)[kept], points[kept])


def test_a_cropped_cloud_encodes_as_the_kept_points_alone():
    """The crop masks points out of the max-pool: the embedding equals the encoder's on the subset,
    and a point moved anywhere outside the spheres leaves it unchanged."""
    torch.manual_seed(0)
    encoder = PointCloudEncoder((16, 32), 8).double().eval()
    cloud = torch.rand(1, 40, 3, dtype=torch.float64)
    centres = torch.tensor([[[0.2, 0.2, 0.2], [0.8, 0.7, 0.5]]], dtype=torch.float64)
    cropped = crop_to_spheres(cloud, centres, 0.3)
    kept = torch.isfinite(cropped).all(dim=-1)[0]
    assert 0 < int(kept.sum()) < 40
    subset = encoder(cloud[:, kept])
    assert torch.allclose(encoder(cropped), subset, atol=1e-12)
    moved = cloud.clone()
    moved[0, ~kept] += 5.0  # still outside every sphere
    assert torch.allclose(encoder(crop_to_spheres(moved, centres, 0.3)), subset, atol=1e-12)
    assert not torch.allclose(encoder(moved), encoder(cloud))
