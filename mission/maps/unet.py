"""U-Net canopy segmenter: trained with torch (optional extra), run from ONNX without torch.

A small U-Net (two down/up levels, 16-32-64 channels, about 0.12 M parameters)
maps the five reflectance bands to canopy logits. Labels come from a canopy
mask raster, or are pseudo-labels from ndvi-otsu. The exported ONNX model
carries the band order and the per-band normalisation in its metadata, and
runs with onnxruntime (or OpenCV's DNN module when onnxruntime is absent).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mission.maps.priority import PriorityError

if TYPE_CHECKING:
    from mission.maps.ortho import Raster

BANDS = ("B", "G", "R", "RE", "NIR")


def _net() -> Any:
    import torch
    from torch import nn

    def block(i: int, o: int) -> Any:
        return nn.Sequential(nn.Conv2d(i, o, 3, padding=1), nn.BatchNorm2d(o), nn.ReLU(inplace=True),
                             nn.Conv2d(o, o, 3, padding=1), nn.BatchNorm2d(o), nn.ReLU(inplace=True))

    class UNet(nn.Module):
        def __init__(self, bands: int = 5, c: int = 16):
            super().__init__()
            self.e1, self.e2, self.mid = block(bands, c), block(c, 2 * c), block(2 * c, 4 * c)
            self.pool = nn.MaxPool2d(2)
            self.u2, self.d2 = nn.ConvTranspose2d(4 * c, 2 * c, 2, stride=2), block(4 * c, 2 * c)
            self.u1, self.d1 = nn.ConvTranspose2d(2 * c, c, 2, stride=2), block(2 * c, c)
            self.out = nn.Conv2d(c, 1, 1)

        def forward(self, x: Any) -> Any:
            a = self.e1(x)
            b = self.e2(self.pool(a))
            m = self.mid(self.pool(b))
            y = self.d2(torch.cat([self.u2(m), b], 1))
            y = self.d1(torch.cat([self.u1(y), a], 1))
            return self.out(y)

    return UNet


def _stack(r: Raster) -> np.ndarray:
    missing = [b for b in BANDS if b not in r.data]
    if missing:
        raise PriorityError(f"{r.path}: the U-Net needs bands {','.join(BANDS)}; missing {','.join(missing)}")
    return np.stack([np.where(r.valid, r.data[b], 0.0) for b in BANDS]).astype(np.float32)


def train(r: Raster, labels: np.ndarray, out: str | Path, steps: int = 300, tile: int = 64, batch: int = 16,
          seed: int = 0, source: str = "", threads: int | None = None) -> dict:
    """Train on random tiles of a raster with per-pixel labels (valid pixels only); export ONNX. ``threads``:
    torch's CPU threads (default every core)."""
    if tile < 4 or tile % 4:
        raise PriorityError(f"--tile {tile}: a multiple of 4 px, at least 4 (the U-Net halves it twice)")
    try:
        import torch
    except ImportError:
        raise PriorityError("train-segmenter needs torch: pip install 'fleet-bridge[unet]'") from None
    torch.manual_seed(seed)
    torch.set_num_threads(threads or os.cpu_count() or 1)
    rng = np.random.default_rng(seed)
    x = _stack(r)
    valid = r.valid
    mean = np.array([x[i][valid].mean() for i in range(len(BANDS))], np.float32)
    std = np.array([x[i][valid].std() + 1e-6 for i in range(len(BANDS))], np.float32)
    xn = np.where(valid, (x - mean[:, None, None]) / std[:, None, None], 0.0).astype(np.float32)
    h, w = valid.shape
    if h < tile or w < tile:
        raise PriorityError(f"{r.path}: raster {w} x {h} px is smaller than one {tile} px tile")
    # tile corners with mostly valid pixels
    ys, xs = np.nonzero(valid[: h - tile + 1, : w - tile + 1])
    keep = [(y, x_) for y, x_ in zip(ys[::37], xs[::37]) if valid[y:y + tile, x_:x_ + tile].mean() > 0.6]
    if len(keep) < 8:
        raise PriorityError(f"{r.path}: too few {tile} px tiles of valid pixels to train on")
    net = _net()()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    lossf = torch.nn.BCEWithLogitsLoss(reduction="none")
    losses = []
    for _step in range(steps):
        idx = rng.integers(0, len(keep), batch)
        xb = np.stack([xn[:, y:y + tile, x_:x_ + tile] for y, x_ in (keep[i] for i in idx)])
        yb = np.stack([labels[y:y + tile, x_:x_ + tile] for y, x_ in (keep[i] for i in idx)]).astype(np.float32)
        vb = np.stack([valid[y:y + tile, x_:x_ + tile] for y, x_ in (keep[i] for i in idx)]).astype(np.float32)
        k = int(rng.integers(4))                           # rotations: rows at any heading
        xb, yb, vb = (np.rot90(a, k, axes=(-2, -1)).copy() for a in (xb, yb, vb))
        logits = net(torch.from_numpy(xb))[:, 0]
        loss = (lossf(logits, torch.from_numpy(yb)) * torch.from_numpy(vb)).sum() / max(vb.sum(), 1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    net.eval()
    out = Path(out)
    torch.onnx.export(net, (torch.zeros(1, len(BANDS), tile, tile),), str(out), input_names=["bands"],
                      output_names=["logits"], dynamo=False, external_data=False,
                      dynamic_axes={"bands": {0: "n", 2: "h", 3: "w"}, "logits": {0: "n", 2: "h", 3: "w"}})
    import onnx

    model = onnx.load(str(out))
    meta = {"bands": ",".join(BANDS), "mean": json.dumps(mean.tolist()), "std": json.dumps(std.tolist()),
            "trained_on": str(source or r.path), "steps": str(steps)}
    for key, text in meta.items():
        model.metadata_props.add(key=key, value=text)
    onnx.save(model, str(out))
    params = sum(p.numel() for p in net.parameters())
    return {"model": str(out), "parameters": params, "loss_first": float(np.mean(losses[:20])),
            "loss_last": float(np.mean(losses[-20:])), "tiles": len(keep)}


def segment_unet(r: Raster, model: str | Path, tile: int = 512) -> np.ndarray:
    """Canopy mask from an ONNX U-Net (no torch): onnxruntime, or OpenCV DNN without it."""
    model = Path(model)
    if not model.exists():
        raise PriorityError(f"{model}: U-Net model not found (train one with fleet-bridge train-segmenter)")
    x = _stack(r)
    try:
        import onnxruntime as ort

        sess = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
        meta = sess.get_modelmeta().custom_metadata_map
        run = lambda a: sess.run(None, {"bands": a})[0]
    except ImportError:
        import cv2
        import onnx

        meta = {p.key: p.value for p in onnx.load(str(model)).metadata_props}
        dnn = cv2.dnn.readNetFromONNX(str(model))

        def run(a: np.ndarray) -> np.ndarray:
            dnn.setInput(a)
            return dnn.forward()
    mean = np.array(json.loads(meta["mean"]), np.float32)[:, None, None]
    std = np.array(json.loads(meta["std"]), np.float32)[:, None, None]
    xn = np.where(r.valid, (x - mean) / std, 0.0).astype(np.float32)
    h, w = r.valid.shape
    out = np.zeros((h, w), bool)
    pad = 16
    for y0 in range(0, h, tile):
        for x0 in range(0, w, tile):
            ya, xa = max(0, y0 - pad), max(0, x0 - pad)
            yb, xb = min(h, y0 + tile + pad), min(w, x0 + tile + pad)
            a = xn[:, ya:yb, xa:xb]
            ph, pw = (-a.shape[1]) % 4, (-a.shape[2]) % 4
            a = np.pad(a, ((0, 0), (0, ph), (0, pw)), mode="reflect" if min(a.shape[1:]) > 4 else "edge")
            logit = run(a[None])[0, 0][: yb - ya, : xb - xa]
            ys, xs = slice(y0 - ya, y0 - ya + min(tile, h - y0)), slice(x0 - xa, x0 - xa + min(tile, w - x0))
            out[y0:y0 + tile, x0:x0 + tile] = logit[ys, xs] > 0
    return out & r.valid
