"""LPIPS in plain torch: loaded from the official on-disk formats, checked against the formula."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from evaluation.lpips import LIN_FILE, TRUNK_FILE, load_lpips, lpips_video

CONVS = {0: (64, 3, 11), 3: (192, 64, 5), 6: (384, 192, 3), 8: (256, 384, 3), 10: (256, 256, 3)}


def _random_weights(seed=0):
    """(torchvision alexnet state_dict, lpips alex.pth state_dict) with random values, the real key names."""
    g = torch.Generator().manual_seed(seed)
    trunk = {}
    for i, (out_c, in_c, k) in CONVS.items():
        trunk[f"features.{i}.weight"] = torch.randn(out_c, in_c, k, k, generator=g) * (2 / (in_c * k * k)) ** 0.5
        trunk[f"features.{i}.bias"] = torch.randn(out_c, generator=g) * 0.01
    trunk["classifier.6.bias"] = torch.zeros(1000)  # the classifier is in the real file and ignored
    lins = {f"lin{k}.model.1.weight": torch.rand(1, c, 1, 1, generator=g) * 0.1
            for k, c in enumerate((64, 192, 384, 256, 256))}
    return trunk, lins


def _reference(trunk, lins, x, y):
    """LPIPS written out from its definition, independently of evaluation/lpips.py."""
    shift = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)

    def feats(img):
        h = (img - shift) / scale
        out = []
        h = F.relu(F.conv2d(h, trunk["features.0.weight"], trunk["features.0.bias"], stride=4, padding=2))
        out.append(h)
        h = F.relu(F.conv2d(F.max_pool2d(h, 3, 2), trunk["features.3.weight"], trunk["features.3.bias"], padding=2))
        out.append(h)
        h = F.relu(F.conv2d(F.max_pool2d(h, 3, 2), trunk["features.6.weight"], trunk["features.6.bias"], padding=1))
        out.append(h)
        for i in (8, 10):
            h = F.relu(F.conv2d(h, trunk[f"features.{i}.weight"], trunk[f"features.{i}.bias"], padding=1))
            out.append(h)
        return out

    total = torch.zeros(x.shape[0])
    for k, (a, b) in enumerate(zip(feats(x), feats(y))):
        a = a / (a.norm(dim=1, keepdim=True) + 1e-10)
        b = b / (b.norm(dim=1, keepdim=True) + 1e-10)
        w = lins[f"lin{k}.model.1.weight"].view(1, -1, 1, 1)
        total += ((a - b) ** 2 * w).sum(1).mean(dim=(1, 2))
    return total


def write_random_weights(d, seed=0):
    """A --lpips-weights directory as users assemble it (alex.pth + alexnet-owt-7be5be79.pth), random values."""
    d.mkdir(parents=True, exist_ok=True)
    trunk, lins = _random_weights(seed)
    torch.save(trunk, d / TRUNK_FILE)
    torch.save(lins, d / LIN_FILE)
    return d


@pytest.fixture(scope="module")
def weights_dir(tmp_path_factory):
    d = write_random_weights(tmp_path_factory.mktemp("lpips"))
    return (d, *_random_weights())


def _images(seed, n=3, size=64):
    return torch.rand(n, 3, size, size, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def test_lpips_properties_and_formula(weights_dir):
    d, trunk, lins = weights_dir
    model = load_lpips(d)
    x, y = _images(1), _images(2)
    dxy, dyx = model(x, y), model(y, x)
    assert dxy.shape == (3,)
    assert torch.equal(model(x, x), torch.zeros(3))
    assert torch.allclose(dxy, dyx, rtol=1e-6, atol=0)
    assert (dxy > 0).all()
    assert torch.allclose(dxy, _reference(trunk, lins, x, y), rtol=1e-5, atol=0)
    # A small perturbation is closer than an unrelated image.
    assert (model(x, (x + 0.05 * _images(3)).clamp(-1, 1)) < dxy).all()


def test_lpips_loads_a_combined_file_with_lpips_module_names(weights_dir, tmp_path):
    d, trunk, lins = weights_dir
    slices = {0: 1, 3: 2, 6: 3, 8: 4, 10: 5}  # lpips.pretrained_networks.alexnet keeps torchvision's indices
    combined = {f"net.slice{slices[int(k.split('.')[1])]}.{k.split('.', 1)[1]}": v
                for k, v in trunk.items() if k.startswith("features.")}
    combined.update(lins)
    combined["scaling_layer.shift"] = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    torch.save(combined, tmp_path / "lpips_alex.pth")
    x, y = _images(4), _images(5)
    assert torch.allclose(load_lpips(tmp_path / "lpips_alex.pth")(x, y), load_lpips(d)(x, y), rtol=0, atol=0)


def test_lpips_refuses_incomplete_weights(weights_dir, tmp_path):
    _, trunk, lins = weights_dir
    with pytest.raises(FileNotFoundError, match="alex.pth"):
        torch.save(trunk, tmp_path / TRUNK_FILE)
        load_lpips(tmp_path)
    torch.save({k: v for k, v in lins.items() if not k.startswith("lin4")}, tmp_path / LIN_FILE)
    with pytest.raises(ValueError, match="lin4.model.1.weight"):
        load_lpips(tmp_path)
    with pytest.raises(FileNotFoundError):
        load_lpips(tmp_path / "nothing-here")


def test_lpips_of_videos(weights_dir):
    model = load_lpips(weights_dir[0])
    g = torch.Generator().manual_seed(0)
    a = torch.randint(0, 256, (2, 3, 32, 32, 3), generator=g, dtype=torch.uint8)
    b = torch.randint(0, 256, (2, 3, 32, 32, 3), generator=g, dtype=torch.uint8)
    assert lpips_video(model, a, a) == 0.0
    frames = [model(a[i, f].permute(2, 0, 1)[None].float() / 127.5 - 1,
                    b[i, f].permute(2, 0, 1)[None].float() / 127.5 - 1)
              for i in range(2) for f in range(3)]
    assert lpips_video(model, a, b) == pytest.approx(float(torch.cat(frames).mean()), rel=1e-5)
    with pytest.raises(ValueError, match="too small"):
        lpips_video(model, a[:, :, :16, :16], b[:, :, :16, :16])
