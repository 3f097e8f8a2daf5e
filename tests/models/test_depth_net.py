"""The depth network: shapes, loss invariances, a short overfit, ONNX parity, training CLI."""

import json
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

from models.depth import (
    DepthNet,
    DepthNetConfig,
    load_depth_model,
    onnx_parts,
    predict_depth,
    save_depth_model,
)
from models.train_depth import DepthTrainConfig, augment_batch, depth_loss, train

TINY = DepthNetConfig(widths=(8, 12, 16), input_size=(64, 32))


def _scene(B: int = 2, H: int = 32, W: int = 64, seed: int = 0):
    """Images whose depth follows their brightness pattern (learnable), [B,3,H,W] + [B,H,W]."""
    rng = np.random.default_rng(seed)
    y = np.linspace(0, 1, H)[:, None] * np.ones((1, W))
    depth = np.stack([1.0 + 4.0 * y + rng.uniform(0, 1) for _ in range(B)])  # [B, H, W]
    img = np.repeat((1.0 / depth)[:, None], 3, 1) * 0.9
    return torch.tensor(img, dtype=torch.float32), torch.tensor(depth, dtype=torch.float32)


def test_shapes_and_dynamic_batch():
    model = DepthNet(TINY).eval()
    for B in (1, 3):
        assert model(torch.rand(B, 3, 32, 64)).shape == (B, 32, 64)
    default = DepthNet()
    assert default(torch.rand(1, 3, 192, 256)).shape == (1, 192, 256)
    n_bytes = sum(p.numel() for p in default.parameters()) * 4
    assert n_bytes < 20e6


def test_loss_is_scale_invariant_in_depth_and_zero_at_truth():
    _, depth = _scene()
    pred = torch.log(depth) + torch.tensor([0.3, -1.2]).reshape(2, 1, 1)  # per-image scale
    loss = depth_loss(pred, depth)
    assert float(loss["total"]) < 1e-5
    noisy = pred + 0.1 * torch.randn_like(pred)
    assert float(depth_loss(noisy, depth)["total"]) > 0.01
    # Invalid pixels are ignored: putting garbage there changes nothing.
    bad = depth.clone()
    bad[:, :4] = float("nan")
    wrong = pred.clone()
    wrong[:, :4] = 50.0
    assert float(depth_loss(wrong, bad)["total"]) < 1e-5


def test_mover_weight_scales_the_l1_of_mover_pixels():
    _, depth = _scene()
    pred = torch.log(depth).clone()
    movers = torch.zeros_like(depth, dtype=torch.bool)
    movers[:, :, :8] = True  # a minority: the per-image median stays a static pixel's
    pred[movers] += 0.5  # movers 0.5 too far in log-depth, the rest exact
    frac = float(movers.float().mean())
    plain = depth_loss(pred, depth, grad_weight=0.0)["ssi"]
    assert float(plain) == pytest.approx(0.5 * frac, rel=1e-5)
    w = 1.0 + 3.0 * movers.float()
    weighted = depth_loss(pred, depth, grad_weight=0.0, weight=w)["ssi"]
    assert float(weighted) == pytest.approx(0.5 * 4 * frac / (1 + 3 * frac), rel=1e-5)
    ones = depth_loss(pred, depth, grad_weight=0.0, weight=torch.ones_like(depth))["ssi"]
    assert float(ones) == pytest.approx(float(plain), rel=1e-6)


def test_overfit_one_batch():
    torch.manual_seed(0)
    model = DepthNet(TINY)
    img, depth = _scene(B=4)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = depth_loss(model(img), depth)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0]


def test_augment_batch_shapes_and_flip_consistency():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (3, 32, 64, 3), dtype=np.uint8)
    depth = np.tile(np.arange(64, dtype=np.float32)[None, None] + 1, (3, 32, 1))
    cfg = DepthTrainConfig(flip_prob=1.0, zoom_prob=0.0, jitter=0.0, noise_sigma=0.0)
    masks = np.zeros((3, 32, 64), bool)
    masks[:, :, :10] = True
    img, d, m = augment_batch(frames, depth, rng, cfg, masks)
    assert img.shape == (3, 3, 32, 64) and d.shape == (3, 32, 64) and m.dtype == bool
    np.testing.assert_allclose(d[0, 0], depth[0, 0, ::-1])
    np.testing.assert_array_equal(m[0, 0], masks[0, 0, ::-1])  # flipped with the depth
    zoomed = replace(cfg, flip_prob=0.0, zoom_prob=1.0)
    _, d, m = augment_batch(frames, depth, rng, zoomed, masks)
    np.testing.assert_array_equal(m, d <= 10)  # cropped with the depth (its column index + 1)
    assert not augment_batch(frames, depth, rng, cfg)[2].any()  # no masks: no movers
    np.testing.assert_allclose(img[0, :, :, 0], frames[0, :, -1].T / 255.0, atol=1e-6)


def test_save_load_predict_depth(tmp_path):
    model = DepthNet(TINY).eval()
    save_depth_model(model, tmp_path / "d.pt")
    loaded = load_depth_model(tmp_path / "d.pt")
    frames = np.random.default_rng(0).integers(0, 255, (3, 48, 80, 3), dtype=np.uint8)
    a, b = predict_depth(frames, model), predict_depth(frames, loaded)
    assert a.shape == (3, 48, 80) and a.dtype == np.float32
    np.testing.assert_allclose(a, b, rtol=1e-5)
    assert (a > 0).all()
    np.testing.assert_allclose(np.median(a.reshape(3, -1), 1), 1.0, rtol=1e-3)


def test_onnx_parts_export_parity(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    model = DepthNet(TINY).eval()
    # Non-trivial BatchNorm statistics so the parity test checks them.
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 1.5)
    (part,) = onnx_parts(model)
    assert part.name == "depth" and part.meta["input_size"] == [64, 32]
    assert part.meta["output"] == "log_depth" and part.dynamic_axes["image"] == {0: "B"}
    path = tmp_path / "depth.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(part.module, part.example_inputs, str(path),
                          input_names=part.input_names, output_names=part.output_names,
                          dynamic_axes=part.dynamic_axes, dynamo=False, opset_version=17)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for B in (1, 3):
        x = torch.rand(B, 3, 32, 64)
        got = session.run(None, {"image": x.numpy()})[0]
        with torch.no_grad():
            ref = model(x).numpy()
        np.testing.assert_allclose(got, ref, atol=part.tolerance["log_depth"])


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    import synth
    from models.data import CacheOptions, generate_cache

    root = tmp_path_factory.mktemp("depth_cache")
    opts = CacheOptions(num_frames=4, image_size=(64, 32), num_tracks=16, geometry=True)
    generate_cache(root / "train", [synth.train_seed(3), synth.train_seed(4)], opts,
                   progress=False)
    generate_cache(root / "eval", [synth.eval_seeds(1)[0]], opts, progress=False)
    return root


def test_train_runs_logs_and_resumes(tiny_cache, tmp_path):
    cfg = DepthTrainConfig(out=str(tmp_path / "run"), steps=4, batch_size=2, val_every=2,
                           val_clips=1, val_frames=2, log_every=2, frames_per_clip=2,
                           cache_dir=str(tiny_cache / "train"), val_dir=str(tiny_cache / "eval"),
                           model=TINY, warmup_steps=1)
    weights = train(cfg)
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    val = [r for r in rows if r["kind"] == "val"]
    assert [r["step"] for r in val] == [2, 4]
    assert all(0 <= r["delta1"] <= 1 and r["abs_rel"] >= 0 for r in val)
    assert load_depth_model(weights).config == TINY

    state_before = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    assert state_before["step"] == 4
    train(replace(cfg, steps=6), resume=True)
    state = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    assert state["step"] == 6
    # a fine-tune: a new run from the saved weights, movers weighted
    tuned = replace(cfg, out=str(tmp_path / "tune"), steps=2, init_from=str(weights),
                    mover_weight=5.0)
    start = load_depth_model(weights).state_dict()
    train(replace(tuned, steps=0))  # no step taken: the weights are the ones started from
    same = load_depth_model(tmp_path / "tune" / "checkpoints" / "weights.pt").state_dict()
    assert all(torch.equal(start[k], same[k]) for k in start)
    train(replace(tuned, out=str(tmp_path / "tune2")))
    assert torch.load(tmp_path / "tune2" / "checkpoints" / "last.pt",
                      weights_only=False)["step"] == 2
    with pytest.raises(ValueError, match="network config differs"):
        train(replace(tuned, out=str(tmp_path / "tune3"), model=DepthNetConfig()))


def test_train_with_batch_workers(tiny_cache, tmp_path):
    cfg = DepthTrainConfig(out=str(tmp_path / "run"), steps=3, batch_size=2, val_every=3,
                           val_clips=1, val_frames=2, log_every=1, frames_per_clip=2,
                           cache_dir=str(tiny_cache / "train"), val_dir=str(tiny_cache / "eval"),
                           model=TINY, warmup_steps=1, data_workers=2)
    train(cfg)
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1, 2, 3]
    assert all(r["clips"] == 2 for r in rows if r["kind"] == "train")
