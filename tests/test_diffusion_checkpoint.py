"""Diffusion checkpoints, training loop and generate API: round trip, corruption -> CheckpointError."""

import numpy as np
import pytest
import torch

from nvmg_warp.errors import CheckpointError, ConfigError
from nvmg_warp.networks.checkpoint import (
    export_fp16,
    load_checkpoint,
    load_denoiser,
    save_checkpoint,
    save_torch_checkpoint,
)
from nvmg_warp.networks.dataset import VoxelDataset, load_dataset, save_dataset
from nvmg_warp.networks.diffusion import GaussianDiffusion
from nvmg_warp.networks.train import TrainConfig, train_diffusion
from nvmg_warp.networks.unet3d import build_model

CFG = {"arch": "unet", "resolution": 8, "class_count": 2, "base_channels": 4, "channel_mult": [1, 2]}
FULL = {"model": CFG, "diffusion": GaussianDiffusion().config(), "classes": ["sphere", "box"], "resolution": 8}


def _data(n=8):
    g = np.indices((8, 8, 8)).transpose(1, 2, 3, 0)
    rng = np.random.default_rng(0)
    occ, lab = [], []
    for i in range(n):
        c, r = rng.uniform(3, 5, 3), rng.uniform(1.5, 3)
        occ.append(((g - c) ** 2).sum(-1) < r * r if i % 2 == 0 else (np.abs(g - c) < r).all(-1))
        lab.append(i % 2)
    return np.stack(occ), np.array(lab)


@pytest.fixture()
def ckpt(tmp_path):
    torch.manual_seed(0)
    m = build_model(CFG)
    path = tmp_path / "m.pt"
    save_checkpoint(path, config=FULL, model_state=m.state_dict(), ema_state=m.state_dict(), step=3)
    return path


def test_checkpoint_round_trip(ckpt):
    model, diffusion, config = load_denoiser(ckpt)
    assert config["classes"] == ["sphere", "box"] and diffusion.timesteps == 1000
    torch.manual_seed(0)
    ref = build_model(CFG)
    for a, b in zip(model.state_dict().values(), ref.state_dict().values()):
        torch.testing.assert_close(a, b)


def test_truncated_checkpoint_raises(ckpt, tmp_path):
    bad = tmp_path / "trunc.pt"
    bad.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_denoiser(bad)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError):
        load_denoiser(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="not found"):
        load_denoiser(tmp_path / "missing.pt")


def test_wrong_keys_raise(ckpt, tmp_path):
    data = torch.load(ckpt, weights_only=True)
    for mutate, pattern in [
        (lambda d: d.pop("model"), "lacks keys"),
        (lambda d: d.update(format="something-else"), "format"),
        (lambda d: d.update(version=99), "version"),
        (lambda d: d["model"].pop(next(iter(d["model"]))), "do not match"),
        (lambda d: d["config"].pop("classes"), "config lacks"),
    ]:
        d = torch.load(ckpt, weights_only=True)
        d["ema"] = None
        d.pop("sha256")  # a file from a writer without the embedded digest: the structural checks speak
        mutate(d)
        p = tmp_path / "bad.pt"
        torch.save(d, p)
        with pytest.raises(CheckpointError, match=pattern):
            load_denoiser(p)
    assert data["format"] == "nvmg-warp/diffusion"


def test_saved_checkpoint_carries_both_digests_and_edits_are_refused(ckpt, tmp_path):
    """save_checkpoint writes the embedded digest and the sidecar; an edited weight or byte is refused."""
    import hashlib

    from nvmg_warp.networks.checkpoint import checksum_path, payload_digest

    side = checksum_path(ckpt)
    assert side.read_text().split() == [hashlib.sha256(ckpt.read_bytes()).hexdigest(), ckpt.name]
    d = torch.load(ckpt, weights_only=True)
    assert d["sha256"] == payload_digest(d)
    # one weight nudged by one float32 ulp, saved by a plain torch.save (no sidecar): the embedded digest
    key = next(iter(d["ema"]))
    d["ema"][key].view(-1)[0] = torch.nextafter(d["ema"][key].view(-1)[0], torch.tensor(1e9))
    torch.save(d, tmp_path / "edited.pt")
    with pytest.raises(CheckpointError, match="edited.pt: SHA-256 mismatch of the weights"):
        load_denoiser(tmp_path / "edited.pt")
    # one byte of the file flipped, sidecar kept: refused before torch.load
    data = bytearray(ckpt.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad = tmp_path / "flipped.pt"
    bad.write_bytes(bytes(data))
    checksum_path(bad).write_text(side.read_text().replace(ckpt.name, bad.name))
    with pytest.raises(CheckpointError, match="flipped.pt: SHA-256 mismatch: the file hashes to"):
        load_denoiser(bad)
    # export_fp16 (how shipped weights are made) writes both as well
    out = export_fp16(ckpt, tmp_path / "small.pt")
    assert checksum_path(out).is_file() and torch.load(out, weights_only=True)["sha256"]
    load_denoiser(out)


def test_config_not_matching_weights_raises(ckpt, tmp_path):
    """The config says 8 base channels but the weights were made with 4."""
    d = torch.load(ckpt, weights_only=True)
    d["config"]["model"] = dict(CFG, base_channels=8)
    save_torch_checkpoint(tmp_path / "mismatch.pt", d)  # re-digested: the config check must speak
    with pytest.raises(CheckpointError, match="do not match"):
        load_denoiser(tmp_path / "mismatch.pt")
    d["config"]["model"] = dict(CFG, arch="nonsense")
    save_torch_checkpoint(tmp_path / "arch.pt", d)
    with pytest.raises(CheckpointError, match="bad config"):
        load_denoiser(tmp_path / "arch.pt")


def test_fp16_export_is_half_and_close(ckpt, tmp_path):
    out = export_fp16(ckpt, tmp_path / "small.pt")
    raw = load_checkpoint(out)
    assert raw["dtype"] == "float16" and raw["optimizer"] is None
    assert all(v.dtype == torch.float16 for v in raw["model"].values() if v.is_floating_point())
    a, _, _ = load_denoiser(ckpt)
    b, _, _ = load_denoiser(out)
    x, t = torch.randn(2, 1, 8, 8, 8), torch.tensor([3, 700])
    with torch.no_grad():
        torch.testing.assert_close(b(x, t, None), a(x, t, None), rtol=0, atol=5e-3)


def test_train_resume_and_mismatch(tmp_path):
    """Training writes last.pt + loss.csv; resuming continues the step count; another config is refused."""
    occ, lab = _data()
    cfg = TrainConfig(steps=3, batch_size=4, log_every=1, ckpt_every=2, warmup_steps=1)
    res = train_diffusion(occ, lab, ["sphere", "box"], model_config=CFG, train_config=cfg, out_dir=tmp_path,
                          device="cpu", val_occupancy=occ[:4], val_labels=lab[:4])
    assert res.step == 3 and len(res.history) == 3 and np.isfinite(res.history[-1].val_loss)
    assert (tmp_path / "loss.csv").read_text().count("\n") == 4
    cfg.steps = 5
    res2 = train_diffusion(occ, lab, ["sphere", "box"], model_config=CFG, train_config=cfg, out_dir=tmp_path,
                           device="cpu", resume=tmp_path / "last.pt")
    assert res2.step == 5 and load_checkpoint(tmp_path / "last.pt")["step"] == 5
    with pytest.raises(CheckpointError, match="mismatch"):
        train_diffusion(occ, lab, ["sphere", "box"], model_config=dict(CFG, base_channels=8), train_config=cfg,
                        out_dir=tmp_path / "b", device="cpu", resume=tmp_path / "last.pt")


def test_dataset_round_trip(tmp_path):
    occ, lab = _data(5)
    p = save_dataset(tmp_path / "d.npz", VoxelDataset(occ, lab, ("sphere", "box")))
    d = load_dataset(p)
    assert d.classes == ("sphere", "box") and d.occupancy.dtype == bool
    np.testing.assert_array_equal(d.occupancy, occ)
    np.testing.assert_array_equal(d.labels, lab)


def test_generate_voxels_shapes_and_seed(ckpt):
    from nvmg_warp.generate import generate_voxels

    a = generate_voxels("box", 3, steps=3, seed=4, weights=ckpt, batch_size=2, redraw=False)
    assert a.shape == (3, 32, 32, 32) and a.dtype == bool  # an 8³ model is upsampled to 32³
    b = generate_voxels("box", 2, steps=3, seed=4, weights=ckpt, batch_size=1, redraw=False)
    np.testing.assert_array_equal(a[:2], b)  # sample i depends on (seed, i) only
    short = torch.load(ckpt, weights_only=True)
    short["config"]["diffusion"]["timesteps"] = 20  # ancestral sampling over all T steps: keep T small
    save_torch_checkpoint(ckpt.with_name("short.pt"), short)
    d = generate_voxels("box", 1, sampler="ddpm", seed=0, weights=ckpt.with_name("short.pt"), clean=False, redraw=False)
    assert d.shape == (1, 32, 32, 32)
    with pytest.raises(ConfigError, match="unknown category"):
        generate_voxels("spaceship", 1, weights=ckpt)
    with pytest.raises(ConfigError, match="sampler"):
        generate_voxels("box", 1, sampler="euler", weights=ckpt)
    with pytest.raises(ConfigError, match="guidance_calls"):
        generate_voxels("box", 1, sampler="ddim", guidance=2.0, guidance_calls=2, weights=ckpt)
    with pytest.raises(ConfigError, match="guidance_calls"):
        generate_voxels("box", 1, steps=3, guidance=2.0, guidance_calls=4, weights=ckpt)
    g = generate_voxels("box", 1, steps=3, seed=4, guidance=2.0, guidance_calls=1, weights=ckpt, redraw=False)
    assert g.shape == (1, 32, 32, 32)
