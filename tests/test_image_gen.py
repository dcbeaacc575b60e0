"""Image path: MuJoCo training renders, the ResNet-18 encoder, image conditioning, image -> voxels."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")


def test_mujoco_offscreen_render_is_a_real_picture():
    from nvmg_warp.data.renders import render_shape, render_shapes

    imgs, views = render_shape("chair", 5, 2, size=64)
    assert imgs.shape == (2, 64, 64, 3) and imgs.dtype == np.uint8 and views.shape == (2, 15)
    for img in imgs:
        assert img.std() > 5  # not a constant frame
        corners = img[[0, 0, -1, -1], [0, -1, 0, -1]]
        assert (corners >= 250).all()  # white background
        shape_px = (np.abs(img.astype(int) - 255).max(axis=2) > 24).mean()
        assert 0.02 < shape_px < 0.8  # the chair covers part of the frame
    assert np.abs(imgs[0].astype(int) - imgs[1]).mean() > 1  # two different random views
    # batching shapes into one OpenGL context gives the same pictures
    batch, _ = render_shapes([("table", 1), ("chair", 5)], 2, size=64)
    # (Mesa's rasterizer may round a handful of edge pixels by one level differently between contexts)
    diff = np.abs(batch[2:].astype(int) - imgs)
    assert diff.max() <= 2 and (diff > 0).mean() < 1e-3, (diff.max(), (diff > 0).mean())


def test_resnet18_topology():
    from nvmg_warp.networks.image_encoder import ResNet18, conv_layer_count

    full = ResNet18(64)
    # torchvision's resnet18 without its 1000-class head: 11 689 512 - 513 000 parameters
    assert sum(p.numel() for p in full.parameters()) == 11_176_512
    assert conv_layer_count(full) == 17
    small = ResNet18(8).eval()
    pooled, tokens = small(torch.rand(3, 3, 96, 96))
    assert pooled.shape == (3, 64) and tokens.shape == (3, 9, 64)


@pytest.mark.parametrize("mode", ["film", "film+xattn"])
def test_conditioning_starts_as_the_unconditional_unet_and_then_depends_on_the_image(mode, single_thread_torch):
    from nvmg_warp.networks.image_cond import ImageConditionedUNet, load_unet_state
    from nvmg_warp.networks.unet3d import build_model

    cfg = {"arch": "unet", "resolution": 8, "class_count": 2, "base_channels": 8, "channel_mult": [1, 2],
           "attention": True}
    torch.manual_seed(0)
    unet = build_model(cfg).eval()
    for p in unet.parameters():  # the zero-initialised output convs would make every output 0
        p.data.normal_(0, 0.1)
    model = ImageConditionedUNet(cfg, encoder_width=8, mode=mode, class_count=2).eval()
    load_unet_state(model, unet.state_dict())
    x, t = torch.randn(2, 1, 8, 8, 8), torch.tensor([3, 700])
    cond = model.encode(torch.rand(2, 3, 64, 64))
    with torch.no_grad():
        ref = unet(x, t, None)
        assert torch.allclose(model(x, t, None, cond), ref, atol=1e-5)
        for p in model.parameters():  # perturb the (zero-initialised) conditioning maps
            p.data.add_(0.05 * torch.randn_like(p))
        out1 = model(x, t, None, cond)
        out2 = model(x, t, None, model.encode(torch.rand(2, 3, 64, 64)))
    assert not torch.allclose(out1, out2, atol=1e-4)


def test_image_checkpoint_roundtrip_and_corrupt_file(tmp_path):
    from nvmg_warp.errors import CheckpointError
    from nvmg_warp.networks.image_cond import build_image_model, load_image_model, save_image_checkpoint

    config = {"unet": {"arch": "unet", "resolution": 8, "class_count": 2, "base_channels": 8, "channel_mult": [1, 2]},
              "encoder": {"width": 8}, "mode": "film+xattn", "diffusion": {"timesteps": 10}, "classes": ["a", "b"],
              "resolution": 8, "image_size": 64}
    model, _ = build_image_model(config)
    path = save_image_checkpoint(tmp_path / "m.pt", model, config, step=7)
    back, diffusion, cfg = load_image_model(path)
    assert cfg == config and diffusion.timesteps == 10
    for k, v in model.state_dict().items():
        assert torch.allclose(back.state_dict()[k].float(), v.half().float())
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="bad.pt"):
        load_image_model(bad)


def test_image_errors_are_clear(tmp_path):
    from PIL import Image

    from nvmg_warp.image_gen import InvalidImageError, prepare_image

    with pytest.raises(InvalidImageError, match="no such image"):
        prepare_image(tmp_path / "missing.png")
    (tmp_path / "zero.png").write_bytes(b"")
    with pytest.raises(InvalidImageError, match="0 bytes"):
        prepare_image(tmp_path / "zero.png")
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(InvalidImageError, match="not a readable image"):
        prepare_image(tmp_path / "text.png")
    Image.new("RGB", (40, 30), (12, 200, 90)).save(tmp_path / "blank.png")
    with pytest.raises(InvalidImageError, match="blank"):
        prepare_image(tmp_path / "blank.png")
    with pytest.raises(InvalidImageError, match="8x8"):
        prepare_image(np.zeros((4, 4, 3), np.uint8))


def test_prepare_crops_a_small_object_like_the_renders(tmp_path):
    from PIL import Image

    from nvmg_warp.image_gen import OBJECT_FILL, prepare_image

    img = np.full((300, 200, 4), 0, np.uint8)  # transparent background
    img[100:140, 50:70] = (200, 40, 40, 255)  # a small opaque red block off-centre
    Image.fromarray(img, "RGBA").save(tmp_path / "photo.png")
    out = prepare_image(tmp_path / "photo.png", 96)
    fg = np.abs(out.astype(int) - 255).max(axis=2) > 24
    rows, cols = np.flatnonzero(fg.any(1)), np.flatnonzero(fg.any(0))
    assert out.shape == (96, 96, 3) and (out[0, 0] == 255).all()
    assert abs((rows[-1] - rows[0] + 1) / 96 - OBJECT_FILL) < 0.05  # the block's long side fills the median share
    assert abs((rows[0] + rows[-1]) / 2 - 47.5) < 3 and abs((cols[0] + cols[-1]) / 2 - 47.5) < 3


def test_generate_image_voxels_from_a_held_out_render(tmp_path, single_thread_torch):
    from PIL import Image

    from nvmg_warp.data.renders import render_shape
    from nvmg_warp.image_gen import default_image_weights, generate_image_voxels

    default_image_weights()  # the shipped weights are part of the package
    img, _ = render_shape("table", 1_000_123, 1)
    Image.fromarray(img[0]).save(tmp_path / "table.png")
    grid, info = generate_image_voxels(tmp_path / "table.png", steps=4, redraw=False, return_info=True)
    assert grid.shape == (32, 32, 32) and grid.dtype == bool and grid.any()
    assert set(info["class_probabilities"]) == {"chair", "table", "lamp", "bench", "airplane"}
    assert abs(sum(info["class_probabilities"].values()) - 1) < 1e-4
    assert info["image"].shape == (96, 96, 3)


def test_sdedit_refine_arithmetic_and_decoder_checkpoint(tmp_path, single_thread_torch):
    from nvmg_warp.errors import CheckpointError
    from nvmg_warp.networks.diffusion import GaussianDiffusion
    from nvmg_warp.networks.image_cond import ImageToVoxels, load_decoder, save_decoder_checkpoint, sdedit_refine

    diffusion = GaussianDiffusion(timesteps=100)
    target = torch.where(torch.rand(2, 1, 8, 8, 8) > 0.7, 1.0, -1.0)
    abar = diffusion.alphas_cumprod.float()

    def oracle(x, t, y):  # the noise that leads exactly back to ``target``
        a = abar[t].view(-1, 1, 1, 1, 1)
        return (x - a.sqrt() * target) / (1 - a).sqrt()

    prob = torch.rand(2, 8, 8, 8)
    assert torch.equal(sdedit_refine(oracle, diffusion, prob, strength=0.0), (2 * prob - 1).unsqueeze(1))
    out = sdedit_refine(oracle, diffusion, prob, strength=0.6, steps=5, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(out, target, atol=1e-4)
    model = ImageToVoxels(encoder_width=8, class_count=3, resolution=16, channels=(16, 8, 8))
    logits, cls = model(torch.rand(2, 3, 64, 64))
    assert logits.shape == (2, 16, 16, 16) and cls.shape == (2, 3)
    cfg = {"encoder": {"width": 8}, "classes": ["a", "b", "c"], "resolution": 16, "image_size": 64,
           "channels": [16, 8, 8], "sdedit": {"strength": 0.5, "steps": 4}}
    path = save_decoder_checkpoint(tmp_path / "d.pt", model, cfg, step=3)
    back, cfg2 = load_decoder(path)
    assert cfg2 == cfg and sum(p.numel() for p in back.parameters()) == sum(p.numel() for p in model.parameters())
    cfg["channels"] = [16, 8]
    save_decoder_checkpoint(tmp_path / "bad.pt", model, cfg)
    with pytest.raises(CheckpointError, match="do not fit"):
        load_decoder(tmp_path / "bad.pt")
