"""Camera -> BEV encoder: the grid_sample convention, the ego-frame lift on both OpenLane-V2 rigs, masking and
padding, the backbone's weights, and the end-to-end token contract."""

import numpy as np
import pytest
import torch
import torchvision

from topogpt.data.cameras.rig import CameraRig, camera_rig, front_crop_rows
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.models.backbone import _conv_bn
from topogpt.models.bev_encoder import BEVEncoder, BEVLift, ImageBackbone, resolve_weights, sample_features

STRIDE = 8
DZ = 0.625


def sensor_rig(preset: str, scale: float = 1 / 8, jitter: int | None = None) -> CameraRig:
    """A preset rig as `CameraRenderer` builds it: subset A's portrait front camera cut to TopoNet's rows."""
    rig = camera_rig(preset, scale)
    if rig.hw[0, 0] > rig.hw[0, 1]:
        rig = rig.cropped(0, *front_crop_rows(int(rig.hw[0, 0])))
    return rig if jitter is None else rig.jittered(jitter)


def rig_tensors(rig: CameraRig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(1, S, 3, 3) K, (1, S, 4, 4) cam_to_ego, (1, S, 2) valid (h, w)."""
    return (torch.tensor(rig.intrinsics)[None], torch.tensor(rig.cam_to_ego)[None], torch.tensor(rig.hw)[None])


def ground_lift(rig: CameraRig, cells=(32, 52)) -> BEVLift:
    """2 m cells on the paper box, 8 bins of 0.625 m with the road height at the centre of bin 4."""
    gz = rig.ground_z
    return BEVLift(PAPER_BEV, cells, (gz - 4.5 * DZ, gz + 3.5 * DZ), 8)


def to_feature_pixels(uv: np.ndarray) -> np.ndarray:
    """Image pixels -> stride-8 feature pixels (pixel centres at integers on both)."""
    return (uv + 0.5) / STRIDE - 0.5


# ------------------------------------------------------------------------------------------- sample_features
@pytest.mark.parametrize("hw", [(4, 8), (5, 7)])
def test_sample_at_integer_pixels_returns_the_pixel(hw):
    h, w = hw
    f = torch.randn(2, 3, h, w)
    v, u = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    px = torch.stack([u, v], -1).float()[None].expand(2, -1, -1, -1)  # (B, h, w, 2)
    out = sample_features(f, px)
    assert out.shape == (2, 3, h, w)
    if hw == (4, 8):  # power-of-two sizes normalise without rounding
        assert torch.equal(out, f)
    torch.testing.assert_close(out, f, atol=1e-6, rtol=0)


def test_sample_at_half_pixels_is_the_mean_of_the_neighbours():
    f = torch.randn(1, 2, 6, 8)
    px = torch.tensor([[[3.5, 2.0], [3.0, 2.5], [3.5, 2.5], [0.25, 0.0]]])  # (1, 4, 2) (u, v)
    out = sample_features(f, px)  # (1, 2, 4)
    torch.testing.assert_close(out[..., 0], (f[..., 2, 3] + f[..., 2, 4]) / 2)
    torch.testing.assert_close(out[..., 1], (f[..., 2, 3] + f[..., 3, 3]) / 2)
    torch.testing.assert_close(out[..., 2], f[..., 2:4, 3:5].mean((-1, -2)))
    torch.testing.assert_close(out[..., 3], 0.75 * f[..., 0, 0] + 0.25 * f[..., 0, 1])


def test_sample_outside_and_masked_is_zero():
    f = torch.randn(1, 2, 4, 8) + 10
    px = torch.tensor([[[-1.0, 1.0], [8.0, 1.0], [2.0, -1.0], [2.0, 4.0], [-50.0, 1e6], [2.0, 1.0]]])
    out = sample_features(f, px)
    assert torch.equal(out[..., :5], torch.zeros(1, 2, 5)) and (out[..., 5] > 5).all()
    valid = torch.tensor([[True] * 5 + [False]])
    assert torch.equal(sample_features(f, px, valid), torch.zeros(1, 2, 6))


def test_sample_bf16_keeps_dtype_and_shape_errors():
    f = torch.randn(2, 3, 4, 8)
    px = torch.rand(2, 5, 7, 2) * torch.tensor([7.0, 3.0])
    out = sample_features(f.bfloat16(), px)
    assert out.dtype == torch.bfloat16 and out.shape == (2, 3, 5, 7)
    torch.testing.assert_close(out.float(), sample_features(f, px), atol=0.05, rtol=0.02)
    with pytest.raises(ValueError, match="pixels"):
        sample_features(f, px[:1])
    with pytest.raises(ValueError, match="features"):
        sample_features(f[0], px)


# ------------------------------------------------------------------------------------------- lift geometry
def test_voxel_cells_are_the_raster_cells():
    bev = BEVGrid(raster_size=(8, 12))
    centres = BEVLift(bev, bev.raster_size, (-1.0, 1.0), 2).voxel_centres()  # (Z, Y, X, 3)
    assert centres.shape == (2, 8, 12, 3)
    colrow = bev.to_pixels(centres[0, ..., :2].double().numpy())  # (Y, X, 2) (col, row)
    rows, cols = np.meshgrid(np.arange(8), np.arange(12), indexing="ij")
    np.testing.assert_allclose(colrow, np.stack([cols, rows], -1), atol=1e-5)
    np.testing.assert_allclose(centres[:, 0, 0, 2].numpy(), [-0.5, 0.5])


# (ego point, x forward / y left, metres) at voxel centres of `ground_lift`: ahead, behind, left, right
POINTS = np.array([[11.0, 3.0], [-5.0, -1.0], [3.0, 9.0], [1.0, -11.0]])


@pytest.mark.parametrize("jitter", [None, 7])
@pytest.mark.parametrize("preset", ["openlanev2_A", "openlanev2_B"])
def test_a_feature_at_a_points_pixel_comes_back_in_its_cell(preset, jitter):
    """THE acceptance test: one distinctive feature per ego point, placed in one camera's stride-8 feature map at
    the pixel where the point projects, is lifted into that point's cell at the height bin of the road (or, for the
    arg-max, its neighbour along the ray), never off the camera ray through the point, and from no other camera."""
    rig = sensor_rig(preset, jitter=jitter)
    h, w = rig.padded_hw(32)
    pts = np.concatenate([POINTS, np.full((len(POINTS), 1), rig.ground_z)], 1)  # (K, 3)
    px, depth, visible = rig.project(pts)  # (S, K, 2), (S, K), (S, K)
    feats = torch.zeros(1, rig.num_cameras, len(pts), h // STRIDE, w // STRIDE)
    cams = []
    for k in range(len(pts)):
        s = int(np.flatnonzero(visible[:, k])[0])
        uf, vf = to_feature_pixels(px[s, k])
        feats[0, s, k, int(round(vf)), int(round(uf))] = 1.0  # channel k: point k, camera s only
        cams.append(s)
    lift = ground_lift(rig)
    bev, count = lift(feats, *rig_tensors(rig)[:2], rig_tensors(rig)[2], (h, w))
    vox = bev.reshape(1, len(pts), 8, 32, 52)[0]  # (K, Z, Y, X)
    centres = lift.voxel_centres().double().numpy()  # (Z, Y, X, 3)
    for k, (x, y, _) in enumerate(pts):
        r, c = int((y - PAPER_BEV.y_range[0]) // 2), int((x - PAPER_BEV.x_range[0]) // 2)
        np.testing.assert_allclose(centres[4, r, c], pts[k], atol=1e-5)  # the point is its voxel's centre
        at_road = vox[k, 4]  # (Y, X)
        # the voxel centre projects within half a feature pixel of the feature per axis: bilinear weight >= 1/4
        assert at_road[r, c] * count[0, 4, r, c] >= 0.25 - 1e-6, (k, float(at_road[r, c]))
        rr, cc = np.unravel_index(int(at_road.argmax()), at_road.shape)
        assert max(abs(rr - r), abs(cc - c)) <= 1, (k, (rr, cc), (r, c))
        # nowhere far from the point's ray: every voxel carrying the feature lies within 2.5 feature pixels' angle
        # of the ray camera -> point (bilinear support 1 pixel + rounding 0.5 per axis); along the ray the depth is
        # ambiguous by design (a single pixel near the horizon reaches many metres)
        origin = rig.cam_to_ego[cams[k], :3, 3]
        ray = (pts[k] - origin) / np.linalg.norm(pts[k] - origin)
        lit = centres[vox[k].numpy() > 0] - origin  # (n, 3)
        cos = lit @ ray / np.linalg.norm(lit, axis=1)
        fov_pixel = 2.5 * STRIDE / rig.intrinsics[cams[k], 0, 0]  # radians of 2.5 feature pixels
        assert len(lit) > 0 and np.degrees(np.arccos(cos.clip(max=1))).max() < np.degrees(fov_pixel), k
        # and only voxels that camera sees carry it
        seen = count[0] > 0
        assert not vox[k][~seen].any()


@pytest.mark.parametrize("preset", ["openlanev2_A", "openlanev2_B"])
def test_lift_samples_every_voxel_where_the_rig_projects_it(preset):
    """Linear-ramp features (u, v, 1) per camera come back as each voxel's feature-pixel coordinates: the lift's
    projection, scaling, validity and camera count agree with `CameraRig.project` on the whole grid."""
    rig = sensor_rig(preset, jitter=3)
    h, w = rig.padded_hw(32)
    hf, wf, s = h // STRIDE, w // STRIDE, rig.num_cameras
    v, u = torch.meshgrid(torch.arange(hf).float(), torch.arange(wf).float(), indexing="ij")
    feats = torch.zeros(1, s, 3 * s, hf, wf)
    for i in range(s):
        feats[0, i, 3 * i : 3 * i + 3] = torch.stack([u, v, torch.ones_like(u)])
    lift = ground_lift(rig, cells=(16, 26))
    bev, count = lift(feats, *rig_tensors(rig), (h, w))
    vox = bev.reshape(3 * s, -1).double().numpy()  # (3 S, P)
    pts = lift.voxel_centres().reshape(-1, 3).double().numpy()  # (P, 3)
    px, depth, _ = rig.project(pts)
    uvf = to_feature_pixels(px)  # (S, P, 2)
    lim = rig.hw[:, None, ::-1] / STRIDE - 0.5  # (S, 1, 2) valid (w, h) in feature pixels
    with np.errstate(invalid="ignore"):
        sees = (depth > 1e-6) & (uvf > -0.5).all(-1) & (uvf < lim).all(-1)  # (S, P)
        margin = np.minimum(np.abs(uvf + 0.5), np.abs(uvf - lim)).min(-1)
    clear = ~(margin < 1e-3)  # not on a validity edge (NaN margin: behind the camera)
    got_sees = vox[2::3] > 0  # (S, P)
    assert np.array_equal(got_sees[clear], sees[clear])
    np.testing.assert_array_equal(count.reshape(-1).numpy()[clear.all(0)], sees.sum(0)[clear.all(0)])
    assert sees.any(1).all() and (~sees.any(0)).any()  # every camera sees some voxels, some voxel none
    inner = sees & clear & (uvf >= 0).all(-1) & (uvf <= np.array([wf - 1, hf - 1])).all(-1)  # no zero blending
    weight = np.where(got_sees, vox[2::3], 1.0)
    got_uv = np.stack([vox[0::3] / weight, vox[1::3] / weight], -1)  # (S, P, 2)
    np.testing.assert_allclose(got_uv[inner], uvf[inner], atol=2e-3)
    np.testing.assert_allclose(vox[2::3][inner], 1.0 / count.reshape(-1).numpy()[inner.nonzero()[1]], rtol=1e-6)


def test_unseen_voxels_are_exactly_zero_and_padding_is_never_sampled():
    rig = sensor_rig("openlanev2_A")
    h, w = rig.padded_hw(32)
    k, c2e, hw = rig_tensors(rig)
    hf, wf, s = h // STRIDE, w // STRIDE, rig.num_cameras
    lift = ground_lift(rig)
    feats = torch.rand(1, s, 4, hf, wf) + 0.5
    bev, count = lift(feats, k, c2e, hw, (h, w))
    vox = bev.reshape(4, 8, 32, 52)
    seen = count[0] > 0
    assert torch.equal(vox[:, ~seen], torch.zeros_like(vox[:, ~seen])) and (vox[:, seen] > 0).all()
    r, c = int(-PAPER_BEV.y_range[0] // 2), int(-PAPER_BEV.x_range[0] // 2)  # the cell at the ego origin
    assert not count[0, :3, r, c].any()  # under the car, 0.6 to 2.5 m below the road: outside every frustum
    # feature pixels lying wholly in a view's padding (rows >= ceil(h / 8), cols >= ceil(w / 8)) are huge
    feats = torch.ones(1, s, 1, hf, wf)
    for i, (vh, vw) in enumerate(rig.hw):
        feats[0, i, :, -(-vh // STRIDE) :] = 1e6
        feats[0, i, :, :, -(-vw // STRIDE) :] = 1e6
    wrong, _ = lift(feats, k, c2e, None, (h, w))  # the whole canvas as image: the padding shows
    assert wrong.max() > 1e5
    bev, count = lift(feats, k, c2e, hw, (h, w))
    assert bev.max() <= 1 + 1e-5 and (bev[0][count[0] > 0] > 0.4).all()
    # views shrunk to nothing: nothing is seen
    bev, count = lift(feats, k, c2e, torch.zeros_like(hw), (h, w))
    assert torch.equal(bev, torch.zeros_like(bev)) and torch.equal(count, torch.zeros_like(count))


def test_lift_is_vectorised_over_the_batch_and_checks_shapes():
    rig_a, rig_b = sensor_rig("openlanev2_B", jitter=1), sensor_rig("openlanev2_B", jitter=2)
    h, w = rig_a.padded_hw(32)
    feats = torch.randn(2, rig_a.num_cameras, 3, h // STRIDE, w // STRIDE)
    lift = ground_lift(rig_a, cells=(16, 26))
    cams = [torch.cat(t) for t in zip(rig_tensors(rig_a), rig_tensors(rig_b), strict=True)]
    both, count = lift(feats, *cams, (h, w))
    one, _ = lift(feats[1:], *rig_tensors(rig_b), (h, w))
    assert both.shape == (2, 3 * 8, 16, 26) and count.shape == (2, 8, 16, 26)
    torch.testing.assert_close(both[1:], one, atol=1e-4, rtol=1e-4)  # float32 geometry, batched vs alone
    with pytest.raises(ValueError, match="cam_to_ego"):
        lift(feats, cams[0], cams[1][:, :, :3], cams[2], (h, w))
    with pytest.raises(ValueError, match="image_hw"):
        lift(feats, cams[0], cams[1], cams[2][..., :1], (h, w))


# ------------------------------------------------------------------------------------------- backbone
def test_backbone_stride_frozen_bn_and_normalisation():
    net = ImageBackbone(depth=18, out_channels=8).train()
    assert not net.bn1.training and net.fuse.training
    before = net.bn1.running_mean.clone()
    out = net(torch.rand(2, 3, 60, 90))
    assert out.shape == (2, 8, 8, 12)  # ceil(Hi / 8), ceil(Wi / 8)
    assert torch.equal(net.bn1.running_mean, before)
    assert ImageBackbone(depth=18, frozen_bn=False).train().bn1.training
    with pytest.raises(ValueError, match="images"):
        net(torch.rand(2, 1, 32, 32))


def test_frozen_bn_is_folded_into_the_convs_and_still_trains():
    """With BatchNorm in eval mode the backbone folds it into the convs: torchvision's own conv-then-BN forward of the
    same modules agrees to float32 rounding, and the BN affine parameters still get gradients."""
    torch.manual_seed(0)
    net = ImageBackbone(depth=18, out_channels=8).train()
    for m in net.modules():  # non-trivial statistics and affine parameters
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_(0, 0.1), m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5), m.bias.data.normal_(0, 0.1)
    assert net._fold_bn() and not ImageBackbone(depth=18, frozen_bn=False).train()._fold_bn()
    x = torch.rand(2, 3, 64, 96)
    y = (x - net.mean) / net.std
    torch.testing.assert_close(_conv_bn(net.conv1, net.bn1, y), net.bn1(net.conv1(y)))
    y = net.maxpool(net.relu(net.bn1(net.conv1(y))))
    for layer in (net.layer1, net.layer2, net.layer3):
        torch.testing.assert_close(net._layer(layer, y), layer(y), rtol=1e-5, atol=1e-5)  # folded vs torchvision's
        y = layer(y)
    out = net(x)
    assert out.is_contiguous()
    out.square().mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for n, p in net.named_parameters() if "bn" in n)


def test_weights_from_a_local_file(tmp_path):
    ref = torchvision.models.resnet18()
    path = tmp_path / "r18.pth"
    torch.save(ref.state_dict(), path)
    net = ImageBackbone(depth=18, weights=str(path))
    assert torch.equal(net.conv1.weight, ref.conv1.weight)
    assert torch.equal(net.layer3[1].bn2.running_var, ref.layer3[1].bn2.running_var)
    missing = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        ImageBackbone(depth=18, weights=missing)
    bad = {k: v for k, v in ref.state_dict().items() if not k.startswith("layer2.")}
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match=r"bad\.pth.*missing keys"):
        ImageBackbone(depth=18, weights=tmp_path / "bad.pth")
    torch.save(ref.state_dict(), tmp_path / "r18_as_34.pth")
    with pytest.raises(ValueError, match="r18_as_34.pth"):
        ImageBackbone(depth=34, weights=tmp_path / "r18_as_34.pth")


def test_weight_names_resolve_without_downloading():
    w18 = torchvision.models.ResNet18_Weights.IMAGENET1K_V1
    assert resolve_weights(18, "IMAGENET1K_V1") is w18
    assert resolve_weights(18, "ResNet18_Weights.IMAGENET1K_V1") is w18
    assert resolve_weights(50, "ResNet50_Weights.IMAGENET1K_V2") is torchvision.models.ResNet50_Weights.IMAGENET1K_V2
    assert resolve_weights(50, None) is None
    assert all(resolve_weights(50, v) is None for v in ("null", "None", "none", ""))  # a command line's None
    with pytest.raises(ValueError, match="resnet18"):
        resolve_weights(18, "ResNet50_Weights.IMAGENET1K_V2")
    with pytest.raises(ValueError, match="IMAGENET1K_V9"):
        resolve_weights(18, "IMAGENET1K_V9")
    with pytest.raises(ValueError, match="depth"):
        resolve_weights(101, None)


# ------------------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def tiny():
    rig = sensor_rig("openlanev2_B", scale=1 / 32)
    h, w = rig.padded_hw(32)
    gen = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (1, rig.num_cameras, 3, h, w), dtype=torch.uint8, generator=gen)
    return BEVGrid(raster_size=(16, 26)), images, rig_tensors(rig)


def make_encoder(bev: BEVGrid, checkpoint: bool = False) -> BEVEncoder:
    torch.manual_seed(0)
    return BEVEncoder(bev, grid=(4, 6), width=32, depth=18, channels=16, z_bins=4, checkpoint=checkpoint)


def test_encoder_shapes_and_gradient_reach_the_backbone(tiny):
    bev, images, (k, c2e, hw) = tiny
    enc = make_encoder(bev).train()
    out = enc(images, k, c2e, hw)
    assert out["tokens"].shape == (1, 24, 32)
    assert out["bev"].shape == (1, 16, 8, 13)  # the raster at half resolution
    assert out["count"].shape == (1, 4, 8, 13) and out["count"].max() >= 1
    out["tokens"].square().mean().backward()
    grad = enc.backbone.conv1.weight.grad
    assert grad is not None and grad.abs().sum() > 0
    # activation checkpointing (backbone layers and lift cameras) changes nothing but memory
    ckpt = make_encoder(bev, checkpoint=True).train()
    out2 = ckpt(images, k, c2e, hw)
    out2["tokens"].square().mean().backward()
    torch.testing.assert_close(out2["tokens"], out["tokens"])
    torch.testing.assert_close(ckpt.backbone.conv1.weight.grad, grad, rtol=1e-4, atol=1e-7)


def test_encoder_float_images_full_canvas_and_bf16_autocast(tiny):
    bev, images, (k, c2e, hw) = tiny
    enc = make_encoder(bev).eval()
    with torch.no_grad():
        ref = enc(images, k, c2e, hw)["tokens"]
        same = enc(images.float() / 255, k, c2e, hw)["tokens"]
        torch.testing.assert_close(same, ref)
        assert enc(images, k, c2e)["tokens"].shape == ref.shape  # image_hw None: the whole canvas
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = enc(images, k, c2e, hw)
    assert torch.isfinite(out["tokens"].float()).all() and out["tokens"].shape == ref.shape


def test_encoder_input_errors_name_the_argument(tiny):
    bev, images, (k, c2e, hw) = tiny
    enc = make_encoder(bev)
    with pytest.raises(ValueError, match="images"):
        enc(images[0], k, c2e, hw)
    with pytest.raises(ValueError, match="intrinsics"):
        enc(images, k[:, :-1], c2e, hw)
    with pytest.raises(ValueError, match="cam_to_ego"):
        enc(images, k, c2e[0], hw)
    with pytest.raises(ValueError, match="grid"):
        BEVEncoder(bev, grid=(9, 6), width=32, depth=18, channels=16)
