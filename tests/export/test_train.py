"""reloc-train global: a tiny real run on kitchen map frames (the loss on fixed triplets falls),
checkpoints that resume exactly, and the CLI's errors."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from rgbd_reloc.export.train import load_checkpoint, load_inputs, main, mine_places, train_global  # noqa: E402

KW = dict(modality="rgb", batch=8, stride=10, max_frames=40, seed=0, log=lambda *a: None)


@pytest.fixture(scope="module")
def frames(kitchen_dir):
    return kitchen_dir


def test_smoke_training_loss_falls_and_resume(tmp_path, frames, xfeat_weights):
    a = tmp_path / "a"
    ck0 = train_global(frames, a, epochs=0, lr=5e-3, xfeat_weights=xfeat_weights, **KW)
    _, st0 = load_checkpoint(ck0)
    assert st0["epoch"] == 0 and st0["history"][0]["init"] == "k-means"
    x, poses, place = load_inputs(frames, st0["conf"], max_frames=40, stride=10)
    assert set(place.tolist()) == {0} and len(x) == 40
    ck = train_global(frames, a, epochs=6, resume=True, lr=5e-3, xfeat_weights=xfeat_weights, **KW)
    losses = [h["loss"] for h in torch.load(ck, weights_only=True)["history"][1:]]
    # the triplet loss on freshly re-mined hard negatives falls as training goes on
    assert np.mean(losses[-2:]) < 0.7 * losses[0], losses
    st = torch.load(ck, weights_only=True)
    assert st["epoch"] == 6 and [h["epoch"] for h in st["history"]] == list(range(7))
    assert (a / "history.json").is_file()
    # the trunk stayed frozen
    assert torch.equal(st["state_dict"]["backbone.net.block1.0.layer.0.weight"],
                       st0["state_dict"]["backbone.net.block1.0.layer.0.weight"])
    # resume continues the run: 2 epochs straight == 1 epoch, then resumed to 2
    b, c = tmp_path / "b", tmp_path / "c"
    kw = {**KW, "max_frames": 40, "stride": 10}
    train_global(frames, b, epochs=2, lr=1e-3, xfeat_weights=xfeat_weights, **kw)
    train_global(frames, c, epochs=1, lr=1e-3, xfeat_weights=xfeat_weights, **kw)
    train_global(frames, c, epochs=2, lr=1e-3, resume=True, xfeat_weights=xfeat_weights, **kw)
    assert torch.load(b / "checkpoint.pt", weights_only=True)["history"][-1]["triplets"] == 35
    sb = torch.load(b / "checkpoint.pt", weights_only=True)["state_dict"]
    sc = torch.load(c / "checkpoint.pt", weights_only=True)["state_dict"]
    # equal up to the reduction order of multi-threaded float kernels on a shared machine
    assert all(torch.allclose(sb[k].float(), sc[k].float(), atol=1e-4, rtol=1e-4) for k in sb)


def test_depth_branch_trains_layer3(tmp_path, frames):
    """ResNet-18 depth branch (default conf: stem..layer2 frozen and cached, layer3 + NetVLAD
    train) at a small size, through the chunked gradient-cached step."""
    ck = train_global(frames, tmp_path / "d", modality="depth", epochs=1, batch=16, stride=10, max_frames=40,
                      height=48, width=64, chunk=20, seed=0, log=lambda *a: None)
    st = torch.load(ck, weights_only=True)
    assert st["conf"]["modality"] == "depth" and st["conf"]["train_from"] == 3
    assert st["history"][-1]["triplets"] > 0 and np.isfinite(st["history"][-1]["loss"])
    from rgbd_reloc.export.global_net import GlobalNet
    torch.manual_seed(0)
    init = GlobalNet(st["conf"])      # the same seeded initialisation as the run
    sd = st["state_dict"]
    assert torch.equal(sd["backbone.layer1.0.conv1.weight"], init.state_dict()["backbone.layer1.0.conv1.weight"])
    assert not torch.equal(sd["backbone.layer3.0.conv1.weight"], init.state_dict()["backbone.layer3.0.conv1.weight"])


def test_places_never_mix():
    """Two places: cross-place pairs are negatives, never positives, whatever their poses."""
    P = np.stack([np.eye(4)] * 6)
    P[:, 0, 3] = np.arange(6) * 0.05
    pos, neg, thrs = mine_places(np.concatenate([P, P]), np.array([0] * 6 + [1] * 6))
    assert len(thrs) == 2 and pos[0, 1] and not pos[0, 6] and neg[0, 6] and not neg[0, 1]


def test_no_triplets_is_an_error(tmp_path, frames):
    with pytest.raises(ValueError, match="no frame has both a positive and a negative"):
        train_global(frames, tmp_path, epochs=1, **{**KW, "max_frames": 24})


def test_cli_errors(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["global", "--frames", str(tmp_path / "empty"), "--modality", "rgb", "--out", str(tmp_path / "o")]) == 2
    assert "empty" in capsys.readouterr().err
    assert main(["global", "--frames", "x", "--modality", "rgb", "--out", "o", "--whiten", "100"]) == 2
    with pytest.raises(SystemExit):
        main(["global", "--help"])
    assert "triplet" in capsys.readouterr().out
