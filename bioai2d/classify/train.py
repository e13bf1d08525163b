"""Training (PyTorch, CPU) and ONNX export: the ``train`` command's work. torch is imported lazily.

Networks (all small enough to train in minutes on 2 cores, and to run in well
under a millisecond per window in onnxruntime):

* ``resnet``: a ResNet on the images (Supp. Fig. 23): a strided 3x3 stem,
  three stages of one basic residual block each (16, 32, 64 channels; the
  last two stride 2), global average pooling, one linear layer;
* ``cnn_lstm``: the first baseline of Supp. Table 4: strided 1-D convolutions
  over the waveform (voltage and charge), then an LSTM over what is left of
  time, its last state to the classes;
* ``tcn``: the second: a temporal convolutional network, residual blocks of
  dilated 1-D convolutions (dilations 1..16) after a strided front end,
  global average pooling.

Every network has one 24-way output over the joint labels (bioai2d.classify.labels);
the exported ONNX graph ends in a softmax, so it outputs probabilities, and
carries its metadata (labels, feature and episode settings, how it was
trained) in the model file itself (``metadata_props["bioai2d"]``), so the
model and what it needs cannot drift apart.
"""

from __future__ import annotations

import json
import time
from typing import Any, Callable

import numpy as np

from ..errors import UserError
from .labels import predicted_joint

ARCHS = ("resnet", "cnn_lstm", "tcn")
TORCH_HINT = ("PyTorch is needed to train models: install the CPU build with `pip install torch==2.13.0` "
              "(an unpinned `pip install torch` pulls a CUDA build of several GB), and `pip install onnx` "
              "to export; or `pip install -e '.[train]'`")


def require_torch():
    try:
        import torch
    except ImportError:
        raise UserError(TORCH_HINT) from None
    try:
        import onnx  # noqa: F401
    except ImportError:
        raise UserError("exporting to ONNX needs the onnx package: `pip install onnx` (or `pip install -e '.[train]'`)") from None
    return torch


def build(arch: str, input_shape: tuple[int, ...], n_out: int = 24, seed: int = 0):
    """A fresh network, its initial weights drawn from ``seed`` (so that ``--seed`` repeats a run)."""
    torch = require_torch()
    torch.manual_seed(seed)
    nn = torch.nn

    class Block(nn.Module):
        def __init__(self, cin, cout, stride):
            super().__init__()
            self.c1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
            self.b1 = nn.BatchNorm2d(cout)
            self.c2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
            self.b2 = nn.BatchNorm2d(cout)
            self.short = None if (cin == cout and stride == 1) else nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

        def forward(self, x):
            y = torch.relu(self.b1(self.c1(x)))
            y = self.b2(self.c2(y))
            return torch.relu(y + (x if self.short is None else self.short(x)))

    class ResNet(nn.Module):
        def __init__(self, cin, width=16):
            super().__init__()
            self.stem = nn.Sequential(nn.Conv2d(cin, width, 3, 2, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU())
            self.layers = nn.Sequential(Block(width, width, 1), Block(width, 2 * width, 2), Block(2 * width, 4 * width, 2))
            self.fc = nn.Linear(4 * width, n_out)

        def forward(self, x):
            return self.fc(self.layers(self.stem(x)).mean(dim=(2, 3)))

    def front(cin, width):
        # 2 kHz -> 125 Hz in four stride-2 stages: a pulse (a few ms) still spans a step
        layers, c = [], cin
        for k in range(4):
            layers += [nn.Conv1d(c, width, 7 if k == 0 else 5, 2, 3 if k == 0 else 2), nn.BatchNorm1d(width), nn.ReLU()]
            c = width
        return nn.Sequential(*layers)

    class CnnLstm(nn.Module):
        def __init__(self, cin, width=32, hidden=64):
            super().__init__()
            self.front = front(cin, width)
            self.lstm = nn.LSTM(width, hidden, batch_first=True)
            self.fc = nn.Linear(hidden, n_out)

        def forward(self, x):
            y = self.front(x).transpose(1, 2)
            _, (h, _) = self.lstm(y)
            return self.fc(h[-1])

    class TBlock(nn.Module):
        def __init__(self, c, d):
            super().__init__()
            self.net = nn.Sequential(nn.Conv1d(c, c, 3, 1, d, dilation=d), nn.BatchNorm1d(c), nn.ReLU(),
                                     nn.Conv1d(c, c, 3, 1, d, dilation=d), nn.BatchNorm1d(c))

        def forward(self, x):
            return torch.relu(x + self.net(x))

    class Tcn(nn.Module):
        def __init__(self, cin, width=32):
            super().__init__()
            self.front = front(cin, width)
            self.blocks = nn.Sequential(*[TBlock(width, d) for d in (1, 2, 4, 8, 16)])
            self.fc = nn.Linear(width, n_out)

        def forward(self, x):
            return self.fc(self.blocks(self.front(x)).mean(dim=2))

    if arch == "resnet":
        if len(input_shape) != 3:
            raise UserError("resnet takes image features (kind: image)")
        return ResNet(input_shape[0])
    if len(input_shape) != 2:
        raise UserError(f"{arch} takes waveform features (kind: waveform)")
    if arch == "cnn_lstm":
        return CnnLstm(input_shape[0])
    if arch == "tcn":
        return Tcn(input_shape[0])
    raise UserError(f"unknown model {arch!r}: one of {', '.join(ARCHS)}")


def fit(model, X: np.ndarray, y: np.ndarray, epochs: int = 12, batch: int = 64, lr: float = 3e-3,
        seed: int = 0, threads: int = 2, weight_decay: float = 1e-4,
        log: Callable[[str], None] = lambda s: None, X_val: np.ndarray | None = None,
        y_val: np.ndarray | None = None, freeze_bn: bool = False) -> dict[str, Any]:
    """AdamW with a one-cycle learning rate; class-balanced sampling (slaps and presses give
    fewer windows than tickles). Returns the training history. ``freeze_bn``: the batch
    norms keep their running statistics (fine-tuning: a loaded model's are its own, and a
    few people's batches would replace them with theirs)."""
    torch = require_torch()
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    rng = np.random.default_rng(seed)
    Xt = torch.from_numpy(np.ascontiguousarray(X, dtype=np.float32))
    yt = torch.from_numpy(np.asarray(y, dtype=np.int64))
    counts = np.bincount(y, minlength=24).astype(float)
    w = 1.0 / np.maximum(counts[y], 1.0)
    w /= w.sum()
    steps = max(1, len(y) // batch)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs * steps)
    lossf = torch.nn.CrossEntropyLoss(label_smoothing=0.05)
    hist: dict[str, Any] = {"epochs": []}
    t0 = time.perf_counter()
    bns = [m for m in model.modules() if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d))]
    for ep in range(epochs):
        model.train()
        if freeze_bn:
            for m in bns:
                m.eval()
        idx = rng.choice(len(y), size=steps * batch, p=w)
        tot, right = 0.0, 0
        for s in range(steps):
            b = torch.from_numpy(idx[s * batch:(s + 1) * batch])
            xb, yb = Xt[b], yt[b]
            out = model(xb)
            loss = lossf(out, yb)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += loss.item() * len(b)
            right += int((predicted_joint(torch.softmax(out.detach(), 1).numpy()) == yb.numpy()).sum())
        rec = {"epoch": ep + 1, "loss": tot / (steps * batch), "train_acc": right / (steps * batch),
               "seconds": time.perf_counter() - t0}
        if X_val is not None and y_val is not None and len(y_val):
            p = predict(model, X_val)
            rec["val_acc"] = float((predicted_joint(p) == y_val).mean())
        hist["epochs"].append(rec)
        log("  epoch %d/%d: loss %.3f, train joint acc (both right) %.3f%s (%.0f s)" % (
            ep + 1, epochs, rec["loss"], rec["train_acc"],
            f", held-out joint acc {rec['val_acc']:.3f}" if "val_acc" in rec else "", rec["seconds"]))
    hist["seconds"] = time.perf_counter() - t0
    model.eval()
    return hist


def load_onnx_weights(net, path, input_shape: tuple[int, ...]) -> None:
    """Set ``net``'s weights from an exported model of the same architecture (fine-tuning).

    The exporter folds each batch norm into the convolution before it (the
    ONNX graph has a weight and a bias per Conv, in the order they run), so
    the convolutions, met in the order the network runs them, take those, and
    each one's batch norm becomes the identity (unit running statistics; its
    shift carries the bias when the convolution has none): the same function
    in eval mode, to round-off, and free to adapt in training."""
    torch = require_torch()
    import onnx
    from onnx import numpy_helper

    from ..errors import UserError

    g = onnx.load(str(path)).graph
    init = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    convs = [[init[n] for n in node.input[1:] if n in init] for node in g.node if node.op_type == "Conv"]
    gemms = [[init[n] for n in node.input[1:] if n in init] for node in g.node if node.op_type == "Gemm"]
    nn = torch.nn
    if any(isinstance(m, nn.LSTM) for m in net.modules()):
        raise UserError(f"{path}: --init takes a resnet or tcn model (an LSTM's weights are not mapped)")
    order: list = []
    outputs: dict[int, object] = {}
    hooks = []

    def hook(m, inp, out):
        order.append((m, inp[0]))
        outputs[id(out)] = m

    for m in net.modules():
        if isinstance(m, (nn.Conv1d, nn.Conv2d, nn.BatchNorm1d, nn.BatchNorm2d, nn.Linear)):
            hooks.append(m.register_forward_hook(hook))
    net.eval()
    with torch.no_grad():
        net(torch.zeros((1, *input_shape), dtype=torch.float32))
    for h in hooks:
        h.remove()
    conv_mods = [m for m, _ in order if isinstance(m, (nn.Conv1d, nn.Conv2d))]
    lin_mods = [m for m, _ in order if isinstance(m, nn.Linear)]
    bn_after = {id(outputs.get(id(x))): m for m, x in order if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d))}
    if len(conv_mods) != len(convs) or len(lin_mods) != len(gemms):
        raise UserError(f"{path}: not this network ({len(convs)} convolutions and {len(gemms)} linear layers, "
                        f"the network has {len(conv_mods)} and {len(lin_mods)})")
    with torch.no_grad():
        for m, wb in zip(conv_mods, convs):
            w, b = wb[0], (wb[1] if len(wb) > 1 else np.zeros(wb[0].shape[0], np.float32))
            if tuple(m.weight.shape) != w.shape:
                raise UserError(f"{path}: a convolution of shape {w.shape}, the network's is {tuple(m.weight.shape)}")
            m.weight.copy_(torch.from_numpy(np.array(w)))
            bn = bn_after.get(id(m))
            if m.bias is not None:
                m.bias.copy_(torch.from_numpy(b))
                b = np.zeros_like(b)
            if bn is None:
                raise UserError(f"{path}: a convolution without a batch norm after it is not mapped")
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0)
            bn.weight.fill_(float(np.sqrt(1.0 + bn.eps)))
            bn.bias.copy_(torch.from_numpy(np.array(b)))
        for m, wb in zip(lin_mods, gemms):
            if tuple(m.weight.shape) != wb[0].shape:
                raise UserError(f"{path}: a linear layer of shape {wb[0].shape}, the network's is {tuple(m.weight.shape)}")
            m.weight.copy_(torch.from_numpy(np.array(wb[0])))
            m.bias.copy_(torch.from_numpy(np.array(wb[1])))


def train_net(arch: str, X: np.ndarray, y: np.ndarray, *, epochs: int, batch: int, lr: float, seed: int,
              threads: int, log: Callable[[str], None] = lambda s: None, X_val: np.ndarray | None = None,
              y_val: np.ndarray | None = None, init=None):
    """A network of ``arch`` built from ``seed`` (or ``init``'s weights: an exported model
    of the same architecture) and fitted to (X, y): (network, history)."""
    net = build(arch, tuple(X.shape[1:]), seed=seed)
    if init is not None:
        load_onnx_weights(net, init, tuple(X.shape[1:]))
    hist = fit(net, X, y, epochs=epochs, batch=batch, lr=lr, seed=seed, threads=threads, log=log,
               X_val=X_val, y_val=y_val, freeze_bn=init is not None)
    return net, hist


def predict(model, X: np.ndarray, batch: int = 512) -> np.ndarray:
    """Softmax probabilities (torch, eval mode)."""
    torch = require_torch()
    model.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(X), batch):
            out.append(torch.softmax(model(torch.from_numpy(np.ascontiguousarray(X[i:i + batch], dtype=np.float32))), 1).numpy())
    return np.concatenate(out) if out else np.zeros((0, 24), np.float32)


def export_onnx(model, input_shape: tuple[int, ...], path, metadata: dict[str, Any]) -> None:
    """The model with a softmax on top, batch dimension dynamic, metadata embedded."""
    torch = require_torch()
    import onnx

    class WithSoftmax(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, x):
            return torch.softmax(self.m(x), dim=1)

    net = WithSoftmax(model).eval()
    dummy = torch.zeros((1, *input_shape), dtype=torch.float32)
    import warnings

    with warnings.catch_warnings():
        # The TorchScript exporter (dynamo=False) needs neither onnxscript nor a
        # torch.export-able model, and handles the LSTM; its deprecation and
        # tracer notes are about features these fixed-shape networks do not use.
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (dummy,), str(path), input_names=["input"], output_names=["probs"],
                          dynamic_axes={"input": {0: "batch"}, "probs": {0: "batch"}}, opset_version=17,
                          dynamo=False)
    m = onnx.load(str(path))
    del m.metadata_props[:]
    entry = m.metadata_props.add()
    entry.key = "bioai2d"
    entry.value = json.dumps(metadata, sort_keys=True)
    m.producer_name = "bioai2d train"
    onnx.save(m, str(path))


def n_params(model) -> int:
    return int(sum(p.numel() for p in model.parameters()))
