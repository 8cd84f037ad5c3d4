"""``reloc-train global``: train a global branch (backbone + NetVLAD) on a map's own frames.

The seed's recipe (DESIGN.md): triplet loss, margin 0.7, the ten hardest negatives per anchor,
Adam lr 1e-4, batch 32 anchors, 10 epochs; RGB at 224x224. Triplets are mined from the poses
(``mining.py``: thresholds scaled to the map's extent, positives must share the view); hard
negatives are re-mined each epoch from descriptors of the whole map cached with the current
network. Loss per anchor a with a positive p (drawn, seeded, among its pose-positives) and negatives n_1..n_10:
mean_j max(0, ||f(a) - f(p)|| - ||f(a) - f(n_j)|| + 0.7), averaged over the batch.

- ``rgb`` (default conf): the XFeat trunk is frozen, so its feature maps are computed once and
  only NetVLAD (and the optional whitening) trains.
- ``depth``: ResNet-18 (to layer3, 1 channel, random init unless ``--imagenet``) + NetVLAD train
  end to end. A batch's distinct frames are run in chunks (``--chunk``) with gradient caching:
  descriptors first without graph, loss gradients w.r.t. them, then each chunk re-run and
  back-propagated, so memory stays bounded and the gradient is that of the whole batch.
NetVLAD's centroids come from k-means (seeded) on backbone features of the map. ``--epochs 0``
stops after that initialisation (the untrained baseline). Checkpoints after every epoch
(``OUT/checkpoint.pt``, a plain dict loadable with ``weights_only=True``), ``--resume`` continues.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
from rgbd_reloc.runtime.core.log import emitter
from rgbd_reloc.runtime.core.progress import progress
from rgbd_reloc.runtime.inference.preprocess import prepare
from rgbd_reloc.runtime.io.frames import open_frames

from .global_net import GlobalNet, make_conf, model_metadata
from . import superpoint_train
from .checkpoint import read_state, write_state
from .mining import hardest, mine_pairs, mining_thresholds
from .netvlad import kmeans

SEED_RECIPE = {"margin": 0.7, "negatives": 10, "lr": 1e-4, "batch": 32, "epochs": 10}


@dataclass(frozen=True)
class TrainConfig:
    """How a global branch is trained (the seed's recipe by default, ``SEED_RECIPE``)."""
    modality: str = "rgb"                  # rgb | depth
    conf_name: str | None = None           # named network conf (global_net.CONFS; None: the modality's)
    epochs: int = SEED_RECIPE["epochs"]    # 0: the k-means initialisation only
    batch: int = SEED_RECIPE["batch"]      # anchors per step
    lr: float = SEED_RECIPE["lr"]
    margin: float = SEED_RECIPE["margin"]
    negatives: int = SEED_RECIPE["negatives"]   # hardest negatives per anchor
    seed: int = 0
    whiten: int | None = None              # learned PCA-whitening to this many dims (512-4096)
    max_frames: int | None = None
    stride: int = 1                        # every n-th frame
    height: int | None = None              # input size (None: the conf's)
    width: int | None = None
    chunk: int = 48                        # frames per forward pass (memory bound)
    positive: str = "random"               # which pose-positive an anchor is paired with (mining.hardest)
    imagenet: str | None = None            # a torchvision ResNet-18 ImageNet state_dict to start from
    xfeat_weights: str | None = None       # the XFeat checkpoint of the xfeat backbone

    def __post_init__(self):
        if self.modality not in ("rgb", "depth"):
            raise ValueError(f"modality must be rgb or depth, got {self.modality!r}")
        if self.whiten is not None and not 512 <= int(self.whiten) <= 4096:
            raise ValueError(f"whiten must lie in 512..4096, got {self.whiten}")
        if self.positive not in ("random", "nearest"):
            raise ValueError(f"positive must be random or nearest, got {self.positive!r}")
        for k in ("epochs", "batch", "negatives", "stride", "chunk"):
            if int(getattr(self, k)) < (0 if k == "epochs" else 1):
                raise ValueError(f"{k} must be at least {0 if k == 'epochs' else 1}, got {getattr(self, k)}")


def scene_key(frames_dir) -> str:
    """Frames of one place share a world frame: a synthetic scene's walks (a folder beside a
    ``scene.json``) group by the scene, any other folder is its own place."""
    p = Path(frames_dir).resolve()
    return str(p.parent if (p.parent / "scene.json").is_file() else p)


def load_inputs(frames_dirs, conf: dict, max_frames: int | None = None, stride: int = 1):
    """Network inputs (N, C, H, W) float32 via the runtime's preprocessing, poses (N, 4, 4) and the
    place index of each frame (N,), from one frame folder or a list of them."""
    dirs = [frames_dirs] if isinstance(frames_dirs, (str, Path)) else list(frames_dirs)
    meta = model_metadata(conf)
    xs, poses, place = [], [], []
    keys: dict[str, int] = {}
    for d in dirs:
        src = open_frames(d)
        if not src.has_poses:
            raise ValueError(f"{d}: training needs poses (poses.txt or per-frame pose files)")
        pid = keys.setdefault(scene_key(d), len(keys))
        idx = list(range(0, len(src), stride))[: max_frames or None]
        for i in progress(idx, desc=f"load {Path(d).name}", total=len(idx)):
            f = src[i]
            if f.pose is None or not np.all(np.isfinite(f.pose)):
                continue
            img = f.depth() if conf["modality"] == "depth" else f.color()
            xs.append(prepare(img, meta)[0][0])
            poses.append(f.pose)
            place.append(pid)
    if len(xs) < 12:
        raise ValueError(f"{', '.join(map(str, dirs))}: {len(xs)} frames with poses; training needs at least 12")
    return torch.from_numpy(np.stack(xs)), np.stack(poses), np.asarray(place)


def mine_places(poses: np.ndarray, place: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Positive/negative masks over all frames: the rule of ``mining.py`` within each place (its
    own extent), and every pair from two different places a negative."""
    n = len(poses)
    pos = np.zeros((n, n), bool)
    neg = place[:, None] != place[None, :]
    thrs = []
    for p in np.unique(place):
        i = np.nonzero(place == p)[0]
        thr = mining_thresholds(poses[i])
        pp, nn = mine_pairs(poses[i], thr)
        pos[np.ix_(i, i)] = pp
        neg[np.ix_(i, i)] = nn
        thrs.append(thr)
    return pos, neg, thrs


@torch.no_grad()
def backbone_features(net: GlobalNet, x: torch.Tensor, chunk: int = 32, desc: str = "frozen cache") -> torch.Tensor:
    """The output of the network's frozen part for every input (the input itself if none)."""
    if not net.frozen_backbone:
        return x
    net.eval()
    out = [net.frozen(x[i:i + chunk]) for i in progress(range(0, len(x), chunk), desc=desc,
                                                         total=(len(x) + chunk - 1) // chunk, unit="chunk")]
    return torch.cat(out)


@torch.no_grad()
def local_features(net: GlobalNet, feats: torch.Tensor, chunk: int = 32, limit: int = 200) -> torch.Tensor:
    """Backbone output maps of up to ``limit`` evenly spaced frames (for k-means / whitening)."""
    net.eval()
    sub = feats[:: max(1, len(feats) // limit)]
    return torch.cat([net.local_features(sub[i:i + chunk].float()) for i in range(0, len(sub), chunk)])


def init_netvlad(net: GlobalNet, maps: torch.Tensor, seed: int, max_features: int = 40000) -> float:
    """k-means (seeded) on L2-normalised local features sampled from backbone maps."""
    g = torch.Generator().manual_seed(seed)
    f = torch.nn.functional.normalize(maps.float(), dim=1).permute(0, 2, 3, 1).reshape(-1, maps.shape[1])
    take = torch.randperm(len(f), generator=g)[:max_features]
    sample = f[take]
    c = kmeans(sample, net.netvlad.clusters, iters=25, seed=seed)
    return net.netvlad.init_from_centroids(c, sample)


@torch.no_grad()
def all_descriptors(net: GlobalNet, x: torch.Tensor, cached_feats: torch.Tensor, chunk: int) -> torch.Tensor:
    """Descriptors of every frame from the cached frozen-part outputs (eval mode)."""
    net.eval()
    return torch.cat([net.head(cached_feats[i:i + chunk].float()) for i in range(0, len(cached_feats), chunk)])


def triplet_loss(da: torch.Tensor, dp: torch.Tensor, dn: torch.Tensor, margin: float) -> torch.Tensor:
    """da, dp (B, D); dn (B, J, D): mean over the batch and negatives of the hinge on L2 distances."""
    pos = torch.linalg.vector_norm(da - dp, dim=1)
    neg = torch.linalg.vector_norm(da[:, None] - dn, dim=2)
    return torch.relu(pos[:, None] - neg + margin).mean()


def _batch_loss_and_step(net, opt, batch, x, feats, margin, chunk) -> tuple[float, float]:
    """One optimiser step on triplets ``batch``; returns (loss, share of active hinges)."""
    uniq = sorted({i for a, p, ns in batch for i in (a, p, *ns.tolist())})
    pos_of = {u: k for k, u in enumerate(uniq)}
    ia = torch.tensor([pos_of[a] for a, _, _ in batch])
    ip = torch.tensor([pos_of[p] for _, p, _ in batch])
    nj = min(len(ns) for _, _, ns in batch)
    ineg = torch.tensor([[pos_of[n] for n in ns[:nj].tolist()] for _, _, ns in batch])
    net.train()
    src = feats

    def run(t):
        return net.head(t.float())
    # pass 1: descriptors without graph; loss gradient w.r.t. them
    with torch.no_grad():
        d = torch.cat([run(src[uniq[i:i + chunk]]) for i in range(0, len(uniq), chunk)])
    d = d.detach().requires_grad_(True)
    loss = triplet_loss(d[ia], d[ip], d[ineg], margin)
    loss.backward()
    grad = d.grad.detach()
    with torch.no_grad():
        active = float((torch.linalg.vector_norm(d[ia] - d[ip], dim=1)[:, None]
                        - torch.linalg.vector_norm(d[ia][:, None] - d[ineg], dim=2) + margin > 0).float().mean())
    # pass 2: re-run each chunk with graph and push the cached gradient through it
    opt.zero_grad(set_to_none=True)
    for i in range(0, len(uniq), chunk):
        out = run(src[uniq[i:i + chunk]])
        out.backward(grad[i:i + chunk])
    opt.step()
    return float(loss.detach()), active


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state()}


def train_global(frames, out_dir, config: TrainConfig | None = None, *, resume: bool = False, log=None,
                 **changes) -> Path:
    """Train (or resume) a global branch; returns the checkpoint path ``out_dir/checkpoint.pt``.

    ``config`` (None: ``TrainConfig()``) with ``changes`` applied field by field."""
    log = emitter(log, "train")
    c = replace(config or TrainConfig(), **changes)
    for f in ([frames] if isinstance(frames, (str, Path)) else frames):
        open_frames(f)          # a malformed or empty folder is reported before any model is loaded
    modality, conf_name, epochs, batch, lr, margin = c.modality, c.conf_name, c.epochs, c.batch, c.lr, c.margin
    negatives, seed, xfeat_weights, whiten, max_frames, stride = (c.negatives, c.seed, c.xfeat_weights, c.whiten,
                                                                   c.max_frames, c.stride)
    height, width, chunk, imagenet, positive = c.height, c.width, c.chunk, c.imagenet, c.positive
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / "checkpoint.pt"
    torch.manual_seed(seed)
    state = None
    if resume and ckpt_path.is_file():
        state = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        conf = state["conf"]
        log(f"resuming {ckpt_path} after epoch {state['epoch']}")
    else:
        conf = make_conf(conf_name or modality, whiten=whiten, height=height, width=width)
    if conf["modality"] != modality:
        raise ValueError(f"conf {conf_name!r} is a {conf['modality']} branch, --modality says {modality}")
    net = GlobalNet(conf, xfeat_weights=xfeat_weights)
    t0 = time.time()
    x, poses, place = load_inputs(frames, conf, max_frames=max_frames, stride=stride)
    pos, neg, thrs = mine_places(poses, place)
    thr = thrs[0] if len(thrs) == 1 else thrs
    log(f"{len(x)} frames of {len(thrs)} place(s), mining {json.dumps(thr)}: "
        f"{int((pos.sum(1) > 0).sum())} anchors with positives, "
        f"mean {pos.sum(1).mean():.1f} positives / {neg.sum(1).mean():.1f} negatives per frame")
    feats = backbone_features(net, x)
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    history = []
    start = 0
    if state is not None:
        net.load_state_dict(state["state_dict"], strict=True)
        opt.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"]["torch"])
        history, start = list(state["history"]), int(state["epoch"])
    else:
        if imagenet and conf["backbone"] == "resnet18":
            from .resnet import load_imagenet
            load_imagenet(net.backbone, torch.load(imagenet, map_location="cpu", weights_only=True), str(imagenet))
        alpha = init_netvlad(net, local_features(net, feats, chunk), seed)
        if net.whiten is not None:
            with torch.no_grad():
                net.whiten.init_pca(torch.cat([net.netvlad(local_features(net, feats[i:i + chunk], chunk))
                                               for i in range(0, len(feats), chunk)]))
        history.append({"epoch": 0, "init": "k-means", "netvlad_alpha": alpha, "seconds": round(time.time() - t0, 1)})
        _save(ckpt_path, net, opt, 0, history, conf, thr, seed, frames)
    rng = np.random.default_rng(seed)
    if start:                   # a resume continues the generator where the last epoch left it
        rng.bit_generator.state = state["np_rng"]
    for epoch in range(start + 1, epochs + 1):
        te = time.time()
        d = all_descriptors(net, x, feats, chunk).numpy()
        trip = hardest(d, pos, neg, negatives, positive=positive, rng=rng)
        if not trip:
            raise ValueError(f"{frames}: no frame has both a positive and a negative under the mining "
                             f"rule {json.dumps(thr)}; the map needs views farther apart or facing away")
        order = rng.permutation(len(trip))
        losses, actives = [], []
        bar = progress(range(0, len(order), batch), desc=f"epoch {epoch}/{epochs}",
                       total=(len(order) + batch - 1) // batch, unit="batch")
        for b in bar:
            lo, a = _batch_loss_and_step(net, opt, [trip[i] for i in order[b:b + batch]], x, feats, margin, chunk)
            losses.append(lo)
            actives.append(a)
        history.append({"epoch": epoch, "loss": round(float(np.mean(losses)), 5),
                        "active_hinges": round(float(np.mean(actives)), 4), "triplets": len(trip),
                        "seconds": round(time.time() - te, 1)})
        log(json.dumps(history[-1]))
        _save(ckpt_path, net, opt, epoch, history, conf, thr, seed, frames, rng)
    (out_dir / "history.json").write_text(json.dumps({"conf": conf, "mining": thr, "history": history,
                                                      "frames": [str(f) for f in ([frames] if isinstance(frames, (str, Path)) else frames)],
                                                      "seed": seed}, indent=1) + "\n")
    return ckpt_path


def save_checkpoint(path, net, conf: dict, opt=None, epoch: int = 0, history=(), mining=None,
                    seed: int = 0, frames=None, rng: np.random.Generator | None = None) -> Path:
    """A plain-dict checkpoint (tensors, numbers, strings; loadable with ``weights_only=True``)."""
    path = Path(path)
    state = {"format": "rgbd-reloc-global/1", "conf": conf, "state_dict": net.state_dict(),
             "optimizer": opt.state_dict() if opt is not None else None, "epoch": int(epoch),
             "history": list(history), "mining": mining, "seed": seed,
             "frames": str(frames) if frames is not None else None, "rng": _rng_state(),
             "np_rng": rng.bit_generator.state if rng is not None else None}
    return write_state(path, state)


def _save(path: Path, net, opt, epoch, history, conf, thr, seed, frames, rng=None) -> None:
    fr = frames if isinstance(frames, (str, Path)) else ", ".join(map(str, frames))
    save_checkpoint(path, net, conf, opt, epoch, history, thr, seed, fr, rng)


def load_checkpoint(path, xfeat_weights=None) -> tuple[GlobalNet, dict]:
    """A trained global branch (eval mode) and its checkpoint dict (loaded with weights_only=True)."""
    state = read_state(path, "global-branch checkpoint", "rgbd-reloc-global/1")
    net = GlobalNet(state["conf"], xfeat_weights=None)
    try:
        net.load_state_dict(state["state_dict"], strict=True)
    except RuntimeError as e:
        raise ValueError(f"{path}: state_dict does not fit its conf: {e}") from e
    return net.eval(), state


def build_parser() -> argparse.ArgumentParser:
    from .paths import shared_dir
    p = argparse.ArgumentParser(prog="reloc-train",
                                description="Train the project's networks: `global` (a NetVLAD branch on a map's "
                                            "own frames; reloc-train global --help) and `superpoint` (the local "
                                            "features, in the paper's three stages; reloc-train superpoint --help).")
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("global", help="train a global branch (NetVLAD) on a frame folder with poses",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g.add_argument("--frames", required=True, nargs="+",
                   help="frame folder(s) with poses (native, TUM or 7-Scenes); walks of one synthetic "
                        "scene (folders beside its scene.json) share a place, other folders are places of their own")
    g.add_argument("--modality", choices=["rgb", "depth"], required=True)
    g.add_argument("--conf", default=None, help="named conf (rgb, rgb-resnet18, depth; default: the modality)")
    g.add_argument("--out", required=True, help="output folder (checkpoint.pt, history.json)")
    g.add_argument("--epochs", type=int, default=SEED_RECIPE["epochs"], help="0 = k-means initialisation only")
    g.add_argument("--batch", type=int, default=SEED_RECIPE["batch"], help="anchors per step")
    g.add_argument("--lr", type=float, default=SEED_RECIPE["lr"])
    g.add_argument("--margin", type=float, default=SEED_RECIPE["margin"])
    g.add_argument("--negatives", type=int, default=SEED_RECIPE["negatives"], help="hardest negatives per anchor")
    g.add_argument("--whiten", type=int, default=None, help="learned PCA-whitening to this many dims (512-4096)")
    g.add_argument("--height", type=int, default=None, help="input height (default: the conf's)")
    g.add_argument("--width", type=int, default=None, help="input width (default: the conf's)")
    g.add_argument("--max-frames", type=int, default=None)
    g.add_argument("--stride", type=int, default=1, help="use every n-th frame")
    g.add_argument("--chunk", type=int, default=48, help="frames per forward pass (memory bound)")
    g.add_argument("--positive", choices=["random", "nearest"], default="random",
                   help="which pose-positive an anchor is paired with (see mining.hardest)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    g.add_argument("--resume", action="store_true", help="continue OUT/checkpoint.pt")
    g.add_argument("--imagenet", default=None, help="torchvision ResNet-18 ImageNet state_dict to start from")
    g.add_argument("--xfeat-weights", default=str(shared_dir() / "weights/xfeat/xfeat.pt"))
    g.set_defaults(func=_cmd_global)
    superpoint_train.add_command(sub)
    return p


def _cmd_global(a) -> Path:
    if a.threads:
        torch.set_num_threads(a.threads)
    conf = TrainConfig(**{f.name: getattr(a, "conf" if f.name == "conf_name" else f.name)
                          for f in fields(TrainConfig)})
    return train_global(a.frames, a.out, conf, resume=a.resume)


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    t = time.time()
    try:
        out = a.func(a)
    except (FileNotFoundError, ValueError) as e:
        print(f"reloc-train: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({time.time() - t:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
