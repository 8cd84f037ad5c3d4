"""``reloc-train superpoint``: SuperPoint trained by the project, in the paper's three stages
(DeTone, Malisiewicz, Rabinovich 2018).

- ``--stage magicpoint``: the detector alone on synthetic shapes drawn on the fly (``shapes.py``)
  with homographic and photometric augmentation (``homography.py``); the descriptor head is not
  trained.
- ``--stage adapt``: homographic adaptation. A detector checkpoint is run on many random
  homographies of each image, the probabilities warped back and averaged, and the local maxima
  kept as pseudo ground truth (``OUT/labels.npz``). The images are the project's own: frames of
  ``reloc-synth`` rooms and crops of the bundled public-domain photographs, never 7-Scenes frames.
- ``--stage superpoint``: detector and descriptor jointly on pairs (a labelled image and its warp
  by a random homography, both photometrically changed; and, when the adapt stage ran with
  ``--rgbd-pairs``, ``rgbd_share`` of each batch two frames of a training room from two poses
  with their correspondences from depth, ``sp_pairs``); the paper's hinge descriptor loss.

Each stage is seeded, checkpoints to ``OUT/checkpoint.pt`` (a plain dict loadable with
``weights_only=True``) and resumes from it with ``--resume``; the losses and the held-out figures
go to ``OUT/log.jsonl``, and the weights at each held-out evaluation to ``OUT/snapshots/``.
``--conf cpu`` is the configuration for a 2-core CPU (a narrower network, ``superpoint.WIDTHS``,
at 120x160); ``--conf full`` is the paper's network and scale for a GPU machine. A finished checkpoint is exported by ``reloc-export superpoint --weights OUT/checkpoint.pt``.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from rgbd_reloc.runtime.core.log import emitter
from rgbd_reloc.runtime.core.progress import progress

from . import sp_losses as L
from .checkpoint import read_state, write_state
from .homography import inside, photometric, sample_homography, warp_image, warp_points
from .shapes import random_shape
from .sp_pairs import FAR, cell_points, rgbd_pairs, training_scene, zoom_factor
from .superpoint import TRAINED_FORMAT as FORMAT
from .superpoint import WIDTHS, SuperPoint, trained_network

STAGES = ("magicpoint", "adapt", "superpoint")


@dataclass(frozen=True)
class SPConfig:
    """One stage's settings; ``PRESETS`` gives them per ``--conf``."""
    widths: str = "cpu"
    height: int = 120
    width: int = 160
    steps: int = 5000
    batch: int = 16
    lr: float = 1e-3
    lr_end: float | None = None     # the learning rate falls from lr to this by a half cosine; None: constant
    seed: int = 0
    log_every: int = 50
    eval_every: int = 500
    save_every: int = 250
    eval_images: int = 64
    threshold: float = 0.015        # detection threshold of the held-out figures and of adaptation
    nms_radius: int = 4
    homographies: int = 48          # adapt: warps per image (the first is the identity)
    images: int = 600               # adapt: images labelled
    rgbd_pairs: bool = False        # adapt: the room frames rendered as RGB-D pairs (sp_pairs)
    rgbd_share: float = 0.5         # superpoint: share of each batch from those pairs, when the labels hold them
    max_blur: int = 7               # the longest motion-blur streak of the photometric change, pixels
    zoom: float = 1.0               # adapt: room cameras' focal length up to this factor (sp_pairs.zoom_factor)


PRESETS = {
    "cpu": {
        "magicpoint": SPConfig(steps=2500, batch=16),
        "adapt": SPConfig(homographies=48, images=4800, rgbd_pairs=True),
        "superpoint": SPConfig(steps=6000, batch=8, lr_end=1e-5),
    },
    # the paper's network and scale (MagicPoint 200k iterations; SuperPoint at 240x320), for a GPU
    "full": {
        "magicpoint": SPConfig(widths="paper", steps=200_000, batch=64, eval_every=5000, save_every=2000,
                               log_every=200),
        "adapt": SPConfig(widths="paper", height=240, width=320, homographies=100, images=20_000, rgbd_pairs=True),
        "superpoint": SPConfig(widths="paper", height=240, width=320, steps=300_000, batch=8, eval_every=5000,
                               save_every=2000, log_every=200),
    },
}


def stage_config(stage: str, conf: str = "cpu", **changes) -> SPConfig:
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; one of {', '.join(STAGES)}")
    if conf not in PRESETS:
        raise ValueError(f"unknown conf {conf!r}; one of {', '.join(PRESETS)}")
    c = replace(PRESETS[conf][stage], **{k: v for k, v in changes.items() if v is not None})
    if c.widths not in WIDTHS:
        raise ValueError(f"unknown widths {c.widths!r}; one of {', '.join(WIDTHS)}")
    if c.height % 8 or c.width % 8:
        raise ValueError(f"image size {c.height}x{c.width}: both sides must be multiples of 8")
    for k in ("steps", "batch", "homographies", "images", "eval_images"):
        if int(getattr(c, k)) < 1:
            raise ValueError(f"{k} must be at least 1, got {getattr(c, k)}")
    if c.zoom < 1.0:
        raise ValueError(f"zoom must be at least 1, got {c.zoom}")
    if c.max_blur < 3:
        raise ValueError(f"max_blur must be at least 3 pixels (the shortest streak drawn), got {c.max_blur}")
    if c.lr_end is not None and not 0.0 <= c.lr_end <= c.lr:
        raise ValueError(f"lr_end must lie in [0, lr={c.lr}], got {c.lr_end}")
    if not 0.0 <= c.rgbd_share <= 1.0:
        raise ValueError(f"rgbd_share must lie in [0, 1], got {c.rgbd_share}")
    return c


def learning_rate(c: SPConfig, step: int) -> float:
    """The rate of optimiser step ``step`` (0-based): ``lr`` throughout, or with ``lr_end`` a half
    cosine from ``lr`` at step 0 to ``lr_end`` at the last step. A function of the step and the
    configured steps alone, so a run resumed with the same ``--steps`` continues its schedule."""
    if c.lr_end is None or c.steps < 2:
        return c.lr
    t = min(max(step / (c.steps - 1), 0.0), 1.0)
    return c.lr_end + 0.5 * (c.lr - c.lr_end) * (1.0 + math.cos(math.pi * t))


# -- data ------------------------------------------------------------------------------------

def valid_mask(H: np.ndarray, h: int, w: int, erode: int = 2) -> np.ndarray:
    """Pixels of a warp that have a source pixel, eroded so that a border's blend is left out."""
    m = warp_image(np.ones((h, w), np.uint8), H, interpolation=cv2.INTER_NEAREST)
    if erode:
        m = cv2.erode(m, np.ones((2 * erode + 1, 2 * erode + 1), np.uint8))
    return m


def augmented(rng: np.random.Generator, img: np.ndarray, pts: np.ndarray, max_blur: int = 7):
    """A homography and photometric change of a labelled image -> (image, points, valid, H)."""
    h, w = img.shape
    H = sample_homography(rng, h, w)
    out = photometric(rng, warp_image(img, H), max_blur)
    q = warp_points(H, pts)
    q = q[inside(q, h, w)]
    return out, q, valid_mask(H, h, w), H


def shapes_batch(rng: np.random.Generator, c: SPConfig, n: int | None = None):
    imgs, pts, valid = [], [], []
    for _ in range(n or c.batch):
        img, p = random_shape(rng, c.height, c.width)
        img, p, v, _ = augmented(rng, img, p, c.max_blur)
        imgs.append(img)
        pts.append(p)
        valid.append(v)
    return imgs, pts, valid


def to_tensor(imgs) -> torch.Tensor:
    return torch.from_numpy(np.stack(imgs).astype(np.float32) / 255.0)[:, None]


def adapt_images(count: int, h: int, w: int, seed: int = 0, log=None, rgbd: bool = False, zoom: float = 1.0
                 ) -> tuple[np.ndarray, dict | None]:
    """(count, h, w) uint8 gray images of the project's own: frames of ``reloc-synth`` training
    rooms (two thirds) and random crops of the bundled public-domain photographs (one third).
    With ``rgbd`` the room frames are pairs of frames with their cell correspondences
    (``sp_pairs.rgbd_pairs``), returned beside the images; else 100 frames along each room's map
    walk, and no pairs. ``zoom``: the rooms' cameras narrowed by up to this factor
    (``sp_pairs.zoom_factor``)."""
    from .synth.textures import PHOTOS, photo
    rng = np.random.default_rng([seed, 17])
    n_photo = count // 3
    n_room = count - n_photo
    bar = progress(None, desc="adapt images", total=count, unit="img")
    pairs = None
    if rgbd:
        pairs = rgbd_pairs(n_room // 2, h, w, seed, bar=bar, zoom=zoom)
        out = list(pairs.pop("images"))
        n_photo = count - len(out)
    else:
        out = _walk_frames(n_room, h, w, seed, bar, zoom=zoom)
    names = sorted(PHOTOS)
    for k in range(n_photo):
        g = cv2.cvtColor(photo(names[k % len(names)]), cv2.COLOR_BGR2GRAY)
        ph, pw = g.shape
        s = rng.uniform(0.35, 1.0)
        ch, cw = int(min(ph, pw * h / w) * s), int(min(pw, ph * w / h) * s)
        y, x = int(rng.integers(0, ph - ch + 1)), int(rng.integers(0, pw - cw + 1))
        out.append(cv2.resize(g[y:y + ch, x:x + cw], (w, h), interpolation=cv2.INTER_AREA))
        bar.update(1)
    bar.close()
    return np.stack(out), pairs


def _walk_frames(n: int, h: int, w: int, seed: int, bar, per_scene: int = 100, zoom: float = 1.0) -> list[np.ndarray]:
    rng = np.random.default_rng([seed, 29])
    out: list[np.ndarray] = []
    for s in range((n + per_scene - 1) // per_scene):
        sc = training_scene(1000 + seed * 100 + s, zoom_factor(rng, zoom))
        idx = np.linspace(0, sc.frame_count("map") - 1, min(per_scene, n - len(out))).round().astype(int)
        poses = sc.poses("map")
        for i in idx:
            color, _, _ = sc.frame("map", int(i), poses)
            out.append(cv2.resize(cv2.cvtColor(color, cv2.COLOR_BGR2GRAY), (w, h), interpolation=cv2.INTER_AREA))
            bar.update(1)
    return out


# -- checkpoints -----------------------------------------------------------------------------

def save_checkpoint(path: Path, stage: str, net: SuperPoint, opt, step: int, c: SPConfig, conf: str,
                    rng: np.random.Generator, gen: torch.Generator, extra: dict | None = None) -> Path:
    state = {"format": FORMAT, "stage": stage, "conf": conf, "config": asdict(c), "layout": net.layout,
             "widths": list(net.widths), "state_dict": net.state_dict(),
             "optimizer": opt.state_dict() if opt is not None else None, "step": int(step),
             "np_rng": rng.bit_generator.state, "torch_gen": gen.get_state(), "extra": extra or {}}
    return write_state(path, state)


def read_checkpoint(path) -> dict:
    return read_state(path, "SuperPoint checkpoint", FORMAT, "reloc-train superpoint")


class _Log:
    def __init__(self, path: Path, log):
        self.path, self.log = path, log

    def __call__(self, entry: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(entry) + "\n")
        self.log(json.dumps(entry))


# -- the training stages ---------------------------------------------------------------------

@torch.no_grad()
def heldout_shapes(net: SuperPoint, c: SPConfig) -> dict:
    """On held-out synthetic shapes (a fixed seed apart from the training draws): precision and
    recall (4 px) of the detections above the threshold, and ``top_k_precision`` (sp_losses)."""
    rng = np.random.default_rng([c.seed, 99])
    imgs, pts, _ = shapes_batch(rng, c, c.eval_images)
    net.eval()
    found, probs = [], []
    for i in range(0, len(imgs), 32):
        prob, _ = net(to_tensor(imgs[i:i + 32]))
        found += L.detections(prob, c.threshold, c.nms_radius)
        probs.append(prob)
    p, r = L.precision_recall(found, pts)
    return {"precision": round(p, 4), "recall": round(r, 4),
            "top_k_precision": round(L.top_k_precision(torch.cat(probs), pts, nms_radius=c.nms_radius), 4),
            "detections_per_image": round(sum(len(f) for f in found) / len(found), 1)}


def _train_loop(stage: str, out: Path, c: SPConfig, conf: str, net: SuperPoint, batch_fn, loss_fn, eval_fn,
                resume: bool, log, extra: dict | None = None) -> Path:
    ckpt = out / "checkpoint.pt"
    logf = _Log(out / "log.jsonl", log)
    rng = np.random.default_rng([c.seed, STAGES.index(stage)])
    gen = torch.Generator().manual_seed(c.seed)
    opt = torch.optim.Adam(net.parameters(), lr=c.lr, betas=(0.9, 0.999))
    step = 0
    if resume and ckpt.is_file():
        state = read_checkpoint(ckpt)
        if state["stage"] != stage:
            raise ValueError(f"{ckpt} is a {state['stage']} checkpoint, not {stage}")
        net.load_state_dict(state["state_dict"], strict=True)
        opt.load_state_dict(state["optimizer"])
        rng.bit_generator.state = state["np_rng"]
        gen.set_state(state["torch_gen"])
        step = int(state["step"])
        log(f"resuming {ckpt} at step {step}")
        if (out / "log.jsonl").is_file():    # entries past the checkpoint are made again
            keep = [x for x in (out / "log.jsonl").read_text().splitlines()
                    if x.strip() and json.loads(x).get("step", 0) <= step]
            (out / "log.jsonl").write_text("".join(k + "\n" for k in keep))
    elif (out / "log.jsonl").exists():
        (out / "log.jsonl").unlink()
    if step == 0:
        logf({"step": 0, "stage": stage, "conf": conf, "config": asdict(c), **eval_fn(net)})
    acc: dict[str, list] = {}
    t0 = time.time()
    bar = progress(range(step, c.steps), desc=f"{stage} (from step {step})" if step else stage,
                   total=c.steps - step, unit="step")
    for step in bar:
        net.train()
        batch = batch_fn(rng)
        loss, parts = loss_fn(net, batch, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        for g in opt.param_groups:
            g["lr"] = learning_rate(c, step)
        opt.step()
        for k, v in {"loss": float(loss.detach()), **parts}.items():
            acc.setdefault(k, []).append(v)
        done = step + 1
        if done % c.log_every == 0 or done == c.steps:
            entry = {"step": done, **{k: round(float(np.mean(v)), 5) for k, v in acc.items()},
                     "lr": float(f"{learning_rate(c, step):.4g}"), "seconds": round(time.time() - t0, 1)}
            acc = {}
            if done % c.eval_every == 0 or done == c.steps:
                entry.update(eval_fn(net))
                # a snapshot per evaluation, for the figures of each checkpoint (keypoint_eval)
                (out / "snapshots").mkdir(exist_ok=True)
                save_checkpoint(out / "snapshots" / f"step-{done:07d}.pt", stage, net, None, done, c, conf, rng, gen,
                                extra)
            logf(entry)
        if done % c.save_every == 0 or done == c.steps:
            save_checkpoint(ckpt, stage, net, opt, done, c, conf, rng, gen, extra)
    return ckpt


def train_magicpoint(out, c: SPConfig, conf: str = "cpu", resume: bool = False, log=None) -> Path:
    log = emitter(log, "train")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(c.seed)                  # the initial weights
    net = SuperPoint("bn", WIDTHS[c.widths])

    def batch_fn(rng):
        return shapes_batch(rng, c)

    def loss_fn(net, batch, gen):
        imgs, pts, valid = batch
        logits, _ = net.heads(to_tensor(imgs))
        labels = L.cell_labels(L.keypoint_map(pts, c.height, c.width), gen)
        v = L.cell_valid(torch.from_numpy(np.stack(valid))[:, None])
        return L.detector_loss(logits, labels, v), {}

    return _train_loop("magicpoint", out, c, conf, net, batch_fn, loss_fn, lambda n: heldout_shapes(n, c),
                       resume, log)


@torch.no_grad()
def adapt(detector, out, c: SPConfig, conf: str = "cpu", images: np.ndarray | None = None, log=None,
          pairs: dict | None = None) -> Path:
    """Homographic adaptation of ``detector`` (a checkpoint path) -> ``OUT/labels.npz`` (images,
    keypoints; the RGB-D pairs among the images, ``sp_pairs``) and ``OUT/adapt.json`` (settings,
    detector, figures). ``images`` (and their ``pairs``) replace the rendered ones."""
    log = emitter(log, "train")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state = read_checkpoint(detector)
    net = trained_network(state, str(detector)).eval()
    if images is None:
        images, pairs = adapt_images(c.images, c.height, c.width, c.seed, log, rgbd=c.rgbd_pairs, zoom=c.zoom)
    h, w = images.shape[1:]
    if h % 8 or w % 8:
        raise ValueError(f"adaptation images {h}x{w}: both sides must be multiples of 8")
    rng = np.random.default_rng([c.seed, 5])
    kps, counts = [], []
    t0 = time.time()
    for img in progress(images, desc="homographic adaptation", total=len(images), unit="img"):
        Hs = [np.eye(3)] + [sample_homography(rng, h, w) for _ in range(c.homographies - 1)]
        warped = [warp_image(img, H) for H in Hs]
        prob = np.concatenate([net(to_tensor(warped[i:i + 16]))[0][:, 0].numpy()
                               for i in range(0, len(warped), 16)])
        acc = np.zeros((h, w), np.float32)
        cnt = np.zeros((h, w), np.float32)
        for H, p in zip(Hs, prob):
            Hi = np.linalg.inv(H)
            acc += warp_image(p, Hi)
            cnt += warp_image(valid_mask(H, h, w).astype(np.float32), Hi, interpolation=cv2.INTER_NEAREST)
        agg = acc / np.maximum(cnt, 1.0)
        pts = L.detections(torch.from_numpy(agg)[None, None], c.threshold, c.nms_radius)[0].numpy()
        kps.append(pts.astype(np.float32))
        counts.append(len(pts))
    offsets = np.cumsum([0] + counts)
    np.savez_compressed(out / "labels.npz", images=images, keypoints=np.concatenate(kps) if kps else
                        np.zeros((0, 2), np.float32), offsets=offsets, **(pairs or {}))
    info = {"stage": "adapt", "conf": conf, "config": asdict(c), "detector": str(Path(detector).resolve()),
            "detector_step": state["step"], "images": int(len(images)), "size": [int(h), int(w)],
            "rgbd_pairs": int(len(pairs["pairs"])) if pairs else 0,
            "keypoints_per_image": {"median": float(np.median(counts)), "mean": round(float(np.mean(counts)), 1),
                                    "min": int(np.min(counts)), "max": int(np.max(counts))},
            "seconds": round(time.time() - t0, 1)}
    (out / "adapt.json").write_text(json.dumps(info, indent=1) + "\n")
    log(json.dumps(info))
    return out / "labels.npz"


def read_labels(path) -> tuple[np.ndarray, list[np.ndarray]]:
    path = Path(path)
    if path.is_dir():
        path = path / "labels.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no pseudo labels (reloc-train superpoint --stage adapt writes them)")
    z = np.load(path)
    off = z["offsets"]
    return z["images"], [z["keypoints"][off[i]:off[i + 1]] for i in range(len(off) - 1)]


def read_pairs(path) -> dict | None:
    """The RGB-D pairs of a labels.npz (``sp_pairs``: pairs, warps, known), None when it has none."""
    path = Path(path)
    z = np.load(path / "labels.npz" if path.is_dir() else path)
    if "pairs" not in z.files or len(z["pairs"]) == 0:
        return None
    return {k: z[k] for k in ("pairs", "warps", "known")}


def pair_batch(rng: np.random.Generator, images, labels, idx, c: SPConfig, rgbd: dict | None = None,
               rgbd_idx=()):
    """Pairs with labels: for each of ``idx``, A the image photometrically changed and B its warp
    by a random homography, changed again; for each of ``rgbd_idx`` (pairs of ``rgbd``), A and B
    two frames of a room, B warped by a homography half the time. Returns (A images, A points,
    A valid, B images, B points, B valid, (n, cells, 2) where each cell centre of A lands in B,
    (n, cells) bool A cells whose correspondence is known)."""
    ia, pa, va, ib, pb, vb, wp, kn = [], [], [], [], [], [], [], []
    h, w = c.height, c.width
    cen = cell_points(h, w)
    for i in idx:
        img, p = images[i], labels[i]
        ia.append(photometric(rng, img, c.max_blur))
        pa.append(p)
        va.append(np.ones((h, w), np.uint8))
        b, q, v, H = augmented(rng, img, p, c.max_blur)
        ib.append(b)
        pb.append(q)
        vb.append(v)
        wp.append(warp_points(H, cen))
        kn.append(np.ones(len(cen), bool))
    for k in rgbd_idx:
        a, b = rgbd["pairs"][k]
        ia.append(photometric(rng, images[a], c.max_blur))
        pa.append(labels[a])
        va.append(np.ones((h, w), np.uint8))
        known, warped = rgbd["known"][k], rgbd["warps"][k]
        if rng.uniform() < 0.5:
            img, q, v, H = augmented(rng, images[b], labels[b], c.max_blur)
            warped = np.where((warped > FAR / 2).all(1, keepdims=True), warp_points(H, warped), warped)
        else:
            img, q, v = photometric(rng, images[b], c.max_blur), labels[b], np.ones((h, w), np.uint8)
        ib.append(img)
        pb.append(q)
        vb.append(v)
        wp.append(warped.astype(np.float32))
        kn.append(known)
    return ia, pa, va, ib, pb, vb, np.stack(wp), np.stack(kn)


def _pair_heads(net: SuperPoint, batch):
    """(logits A, descriptors A, logits B, descriptors B) of a pair batch."""
    la, da = net.heads(to_tensor(batch[0]))
    lb, db = net.heads(to_tensor(batch[3]))
    return la, da, lb, db


def superpoint_losses(net: SuperPoint, batch, gen, c: SPConfig, heads=None):
    """The detector losses of both images plus the descriptor loss; ``heads``: the network's
    outputs on the batch when already computed (``_pair_heads``)."""
    ia, pa, va, ib, pb, vb, warped, known = batch
    la, da, lb, db = heads if heads is not None else _pair_heads(net, batch)
    vcb = L.cell_valid(torch.from_numpy(np.stack(vb))[:, None])
    det = L.detector_loss(la, L.cell_labels(L.keypoint_map(pa, c.height, c.width), gen)) + \
        L.detector_loss(lb, L.cell_labels(L.keypoint_map(pb, c.height, c.width), gen), vcb)
    desc, pos = L.descriptor_loss(da, db, torch.from_numpy(warped), torch.from_numpy(known), vcb)
    return det + desc, {"detector": float(det.detach()), "descriptor": float(desc.detach()), "positives": pos}


@torch.no_grad()
def heldout_pairs(net: SuperPoint, images, labels, idx, c: SPConfig, rgbd: dict | None = None,
                  rgbd_idx=()) -> dict:
    """Held-out images (and RGB-D pairs): the losses, and the share of cells of A whose nearest
    descriptor in B (over all of B's cells) is the cell they land on (``_nn`` per kind of pair)."""
    rng = np.random.default_rng([c.seed, 98])
    net.eval()
    out = {}
    kinds = [("", list(idx), [])] + ([("_rgbd", [], list(rgbd_idx))] if len(rgbd_idx) else [])
    for tag, hi, ri in kinds:
        batch = pair_batch(rng, images, labels, hi, c, rgbd, ri)
        heads = _pair_heads(net, batch)
        loss, parts = superpoint_losses(net, batch, torch.Generator().manual_seed(0), c, heads)
        _, da, _, db = heads
        b, d, hc, wc = da.shape
        fa = torch.nn.functional.normalize(da.reshape(b, d, -1), dim=1)
        fb = torch.nn.functional.normalize(db.reshape(b, d, -1), dim=1)
        cen = L.cell_centres(hc, wc)
        warped = torch.from_numpy(batch[6])                              # (B, N, 2)
        near = torch.cdist(warped, cen[None].expand(b, -1, -1)).argmin(2)
        ok = L.inside_t(warped, c.height, c.width) & torch.from_numpy(batch[7])
        best = torch.einsum("bdn,bdm->bnm", fa, fb).argmax(2)
        hit = ((best == near) & ok).sum().item() / max(ok.sum().item(), 1)
        out.update({f"heldout{tag}_loss": round(float(loss), 5), f"heldout{tag}_detector": round(parts["detector"], 5),
                    f"heldout{tag}_descriptor": round(parts["descriptor"], 5), f"heldout{tag}_nn_cell": round(hit, 4)})
    return out


def train_superpoint(labels, out, c: SPConfig, conf: str = "cpu", init=None, resume: bool = False, log=None) -> Path:
    log = emitter(log, "train")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    images, kps = read_labels(labels)
    rgbd = read_pairs(labels) if c.rgbd_share > 0 else None
    if images.shape[1:] != (c.height, c.width):
        raise ValueError(f"labels are {images.shape[1]}x{images.shape[2]} images; the stage is set for "
                         f"{c.height}x{c.width} (--height/--width)")
    n_hold = max(8, min(64, len(images) // 10))
    if len(images) < n_hold + c.batch:
        raise ValueError(f"{labels}: {len(images)} labelled images; the stage needs at least {n_hold + c.batch}")
    hold = np.arange(len(images) - n_hold, len(images))
    train = np.arange(len(images) - n_hold)
    n_rgbd = int(round(c.batch * c.rgbd_share)) if rgbd is not None else 0
    rgbd_train = rgbd_hold = np.zeros(0, int)
    if n_rgbd:
        # the last tenth of the pairs held out, and their images kept out of every training pair
        pimg = rgbd["pairs"]
        cut = int(pimg[len(pimg) - max(2, len(pimg) // 10), :].min())
        rgbd_hold = np.flatnonzero(pimg.min(1) >= cut)
        rgbd_train = np.flatnonzero(pimg.max(1) < cut)
        train = train[(train < cut) | (train > pimg.max())]
        if len(rgbd_train) < n_rgbd:
            raise ValueError(f"{labels}: {len(rgbd_train)} RGB-D training pairs; a batch needs {n_rgbd}")
    torch.manual_seed(c.seed)
    net = SuperPoint("bn", WIDTHS[c.widths])
    if init is not None and not (resume and (out / "checkpoint.pt").is_file()):
        st = read_checkpoint(init)
        if tuple(st["widths"]) != net.widths:
            raise ValueError(f"{init}: widths {st['widths']} differ from the stage's {list(net.widths)}")
        net.load_state_dict(st["state_dict"], strict=True)
        log(f"starting from {init} ({st['stage']}, step {st['step']})")

    def batch_fn(rng):
        ri = rng.choice(rgbd_train, n_rgbd, replace=False) if n_rgbd else ()
        return pair_batch(rng, images, kps, rng.choice(train, c.batch - n_rgbd, replace=False), c, rgbd, ri)

    return _train_loop("superpoint", out, c, conf, net, batch_fn, lambda n, b, g: superpoint_losses(n, b, g, c),
                       lambda n: heldout_pairs(n, images, kps, hold, c, rgbd, rgbd_hold), resume, log,
                       extra={"labels": str(Path(labels).resolve()), "init": str(init) if init else None})


def add_command(sub) -> None:
    p = sub.add_parser("superpoint", help="train SuperPoint: magicpoint, adapt, superpoint stages",
                       description=__doc__, formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("--stage", choices=STAGES, required=True)
    p.add_argument("--out", required=True, help="the stage's folder (checkpoint.pt, log.jsonl; adapt: labels.npz)")
    p.add_argument("--conf", choices=sorted(PRESETS), default="cpu",
                   help="cpu: narrow network at 120x160 for this 2-core machine; full: the paper's, for a GPU")
    p.add_argument("--detector", default=None, help="adapt: the MagicPoint (or SuperPoint) checkpoint.pt to adapt")
    p.add_argument("--labels", default=None, help="superpoint: the adapt stage's folder or labels.npz")
    p.add_argument("--init", default=None,
                   help="superpoint: start from this checkpoint (default: the detector the labels were made with)")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps (default: the conf's)")
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--lr", type=float, default=None, help="the (starting) learning rate (default: the conf's)")
    p.add_argument("--lr-end", type=float, default=None,
                   help="let the rate fall from --lr to this by a half cosine over the steps (default: "
                        "the conf's; cpu's superpoint stage falls to 1e-5, the others keep --lr; "
                        "equal to --lr: constant)")
    p.add_argument("--images", type=int, default=None, help="adapt: images to label")
    p.add_argument("--homographies", type=int, default=None, help="adapt: warps per image")
    p.add_argument("--rgbd-pairs", action=argparse.BooleanOptionalAction, default=None,
                   help="adapt: render the room frames as pairs of RGB-D frames with their correspondences, "
                        "for the superpoint stage's --rgbd-share (default: on)")
    p.add_argument("--rgbd-share", type=float, default=None,
                   help="superpoint: share of each batch from pairs of RGB-D frames of a room (labels of "
                        "the adapt stage hold them; 0: homography pairs only)")
    p.add_argument("--zoom", type=float, default=None, metavar="FACTOR",
                   help="adapt: each training room's camera gets its focal length multiplied by a factor drawn "
                        "log-uniformly from 1 to FACTOR, so that the images show the scene's detail at the pixel "
                        "scale of frames larger than the training size (default: the conf's)")
    p.add_argument("--max-blur", type=int, default=None, metavar="PX",
                   help="magicpoint, superpoint: the longest motion-blur streak of the photometric change, in "
                        "pixels of the training images (default: the conf's)")
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--resume", action="store_true", help="continue OUT/checkpoint.pt")
    p.set_defaults(func=_cmd)


def _cmd(a) -> Path:
    if a.threads:
        torch.set_num_threads(a.threads)
    c = stage_config(a.stage, a.conf, steps=a.steps, batch=a.batch, lr=a.lr, lr_end=a.lr_end,
                     images=a.images, homographies=a.homographies, height=a.height, width=a.width, seed=a.seed,
                     rgbd_pairs=a.rgbd_pairs, rgbd_share=a.rgbd_share, max_blur=a.max_blur,
                     zoom=a.zoom)
    if a.stage == "magicpoint":
        return train_magicpoint(a.out, c, a.conf, resume=a.resume)
    if a.stage == "adapt":
        if not a.detector:
            raise ValueError("--stage adapt needs --detector (a magicpoint checkpoint.pt)")
        return adapt(a.detector, a.out, c, a.conf)
    if not a.labels:
        raise ValueError("--stage superpoint needs --labels (the adapt stage's folder)")
    init = a.init
    if init is None:
        meta = Path(a.labels) / "adapt.json" if Path(a.labels).is_dir() else Path(a.labels).with_name("adapt.json")
        if meta.is_file():
            init = json.loads(meta.read_text()).get("detector")
    return train_superpoint(a.labels, a.out, c, a.conf, init=init, resume=a.resume)
