"""Fixtures shared by the test modules: small synthetic masks and vote fields, the demo config, and a
tiny TOD-layout dataset."""
from pathlib import Path

import pytest
import torch

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _ellipse(H, W, cu, cv, au, av):
    vv, uu = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    return ((uu - cu) / au) ** 2 + ((vv - cv) / av) ** 2 < 1


def _rotate_votes(field, noise_rad, seed):
    g = torch.Generator().manual_seed(seed)
    B, K, _, H, W = field.shape
    a = torch.randn(B, K, H, W, generator=g) * noise_rad
    c, s = torch.cos(a), torch.sin(a)
    return torch.stack([c * field[:, :, 0] - s * field[:, :, 1], s * field[:, :, 0] + c * field[:, :, 1]], 2)


@pytest.fixture(scope="session")
def ellipse():
    """``ellipse(H, W, cu, cv, au, av)``: (H, W) bool mask of the ellipse centred at pixel (cu, cv) with
    semi-axes au (along u) and av (along v)."""
    return _ellipse


@pytest.fixture(scope="session")
def rotate_votes():
    """``rotate_votes(field, noise_rad, seed)``: every vote of a (B,K,2,H,W) field rotated by an
    independent N(0, noise_rad) angle (seeded)."""
    return _rotate_votes


@pytest.fixture(scope="session")
def demo_config() -> Path:
    """configs/demo.yaml."""
    return CONFIGS / "demo.yaml"


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    """A tiny synthetic TOD-layout set: mug_0, textures 0 and 1, one pose of 4 frames, 1/10 scale."""
    from mvpvnet.data.synth import generate
    root = tmp_path_factory.mktemp("synth")
    generate(root, objects=["mug_0"], textures=[0, 1], poses=1, frames=4, scale=0.1, seed=0)
    return root


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory):
    """A real, small trained network: the demo recipe (the CPU-sized mono PVNet) for 300 steps on a tiny
    synthetic bottle_0 set at 1/4 scale (textures 0-2, 4 one-frame sequences each; texture 0 held out).
    Returns (checkpoint path, data root). About half a minute on two cores."""
    from mvpvnet.config import load_config
    from mvpvnet.data.synth import generate
    from mvpvnet.train.trainer import train
    root = tmp_path_factory.mktemp("trained_data")
    generate(root, objects=["bottle_0"], textures=[0, 1, 2], poses=4, frames=1, scale=0.25, seed=1,
             texture_per_pose=True, progress=False)
    out = tmp_path_factory.mktemp("trained_runs")
    cfg = load_config(CONFIGS / "demo.yaml", [
        f"data.root={root}", f"train.out_dir={out}", "name=tiny", "train.max_steps=300", "train.val_every=1000",
        "train.batch_size=8", "augment.crop_px=[48, 64]", "data.max_val_samples=2", "train.log_every=100",
        "train.threads=2", "eval.overlays=0"])
    res = train(cfg)[0]
    return res.last_checkpoint, root
