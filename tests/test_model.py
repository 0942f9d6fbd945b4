"""Joint diffusion model: sampler contract, checkpoint round trip, shipped weights, tiny training."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from worlds import toy_scene

from diffusearch.model import DiffusionModel, JointModel, ModelConfig, SamplerConfig, VPSchedule
from diffusearch.model import data as md
from diffusearch.model.denoiser import timestep_embedding, trim_padding
from diffusearch.model.sampler import sample
from diffusearch.model.scheduler import step
from diffusearch.model.loss import diffusion_loss
from diffusearch.scene import features as ft

torch.set_num_threads(1)
SMALL = ModelConfig(d_model=32, heads=2, encoder_layers=1, dit_layers=1)


def _batch(scenes):
    return ft.as_torch(ft.collate([ft.featurize(s) for s in scenes]))


@pytest.mark.parametrize("solver", ["ddim", "dpmpp2m"])
def test_solver_with_oracle_x0_recovers_x0(solver):
    sched = VPSchedule()
    x0 = torch.randn(2, 3, 81, 4)
    cur = x0[:, :, 0].clone()
    out = sample(lambda x, t: x0, cur, sched, SamplerConfig(steps=5, solver=solver, smooth_degree=0),
                 torch.Generator().manual_seed(0))
    torch.testing.assert_close(out, x0, atol=1e-5, rtol=0)


def test_step_to_zero_returns_x0():
    sched = VPSchedule()
    x0, xt = torch.randn(4), torch.randn(4)
    out, _ = step(sched, xt, x0, 0.3, 0.0, solver="ddim")
    torch.testing.assert_close(out, x0)


def test_sampler_pins_the_current_state():
    torch.manual_seed(0)
    m = DiffusionModel(JointModel(SMALL))
    b = _batch([toy_scene(seed=1), toy_scene(seed=2, n_agents=2)])
    out = m.sample_tensors(b, seed=0, steps=4)
    cur = b["target"][:, :, 0]
    present = b["target_mask"][:, :, 0]
    torch.testing.assert_close(out[:, :, 0][present], cur[present], atol=1e-5, rtol=0)
    assert not torch.allclose(out[:, 0, 1:], out[:, 0, :1].expand(-1, 80, -1))  # it moves
    pred = m.propose(toy_scene(seed=1), guidance=False, steps=4)
    assert pred.ego.shape == (80, 4) and pred.agents.shape == (5, 80, 4)
    assert np.isfinite(pred.ego).all()


def test_sampler_deadline_returns_the_latest_clean_estimate():
    """A deadline already passed: one denoiser call, its x0 (present pinned) is the sample."""
    calls = []
    target = torch.linspace(0, 1, 9).reshape(1, 1, 9, 1).expand(1, 2, 9, 4).clone()

    def x0_fn(x, t):
        calls.append(float(t[0]))
        return target + 0.1 * x

    current = torch.zeros(1, 2, 4)
    sched = VPSchedule()
    cfg = SamplerConfig(steps=5, smooth_degree=0)
    gen = torch.Generator().manual_seed(0)
    out = sample(x0_fn, current, sched, cfg, gen, horizon=9, deadline=0.0)
    assert len(calls) == 1 and torch.all(out[:, :, 0] == 0)
    full = sample(x0_fn, current, sched, cfg, torch.Generator().manual_seed(0), horizon=9)
    assert len(calls) == 1 + 5 and not torch.allclose(out, full)


def _attention_reference(mod, q_in, kv_in, mask):
    """Multi-head attention with the module's own q / kv / o projections and a bool key mask."""
    b, n, d = q_in.shape
    m, h = kv_in.shape[1], mod.h
    q = mod.q(q_in).view(b, n, h, d // h).transpose(1, 2)
    k, v = mod.kv(kv_in).view(b, m, 2, h, d // h).permute(2, 0, 3, 1, 4)
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None])
    return mod.o(out.transpose(1, 2).reshape(b, n, d))


def test_denoiser_step_matches_the_unfused_blocks():
    """The sampler's path (scene keys/values cached, q+kv and all adaLN projections stacked)
    computes what the blocks' separate layers compute."""
    torch.manual_seed(0)
    net = JointModel(SMALL)
    with torch.no_grad():
        for p in net.parameters():  # adaLN-Zero starts at zero: make every path count
            p.normal_(0.0, 0.2)
    b = _batch([toy_scene(seed=1), toy_scene(seed=2, n_agents=2)])
    tok, tm = net.encode(b)
    am = b["target_mask"][:, :, 0]
    x, t = torch.randn(2, 11, 81, 4), torch.tensor([0.3, 0.7])
    den = net.denoiser
    got = den.step(x, t, den.context(tok, tm, am))
    k = am.shape[1]
    slot = torch.cat([den.slot[:1], den.slot[1:].expand(k - 1, -1)])
    h = den.inp(x.reshape(2, k, -1)) + den.agent_proj(tok[:, :k]) + slot
    c = den.time(timestep_embedding(t, h.shape[-1]))
    for blk in den.blocks:
        sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = blk.ada(F.silu(c))[:, None].chunk(9, -1)
        y = blk.n1(h) * (1 + sc1) + sh1
        h = h + g1 * _attention_reference(blk.self_attn, y, y, am)
        y = blk.n2(h) * (1 + sc2) + sh2
        h = h + g2 * _attention_reference(blk.cross_attn, y, tok, tm)
        h = h + g3 * blk.mlp(blk.n3(h) * (1 + sc3) + sh3)
    sh, sc = den.final_ada(F.silu(c))[:, None].chunk(2, -1)
    want = den.out(den.final_norm(h) * (1 + sc) + sh).view_as(x)
    torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(den(x, t, tok, tm, am), got)  # training path = sampling path


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(1)
    m = DiffusionModel(JointModel(SMALL), info={"note": "test"})
    m.net.set_stats({"target_std": np.array([40.0, 3.0, 0.2, 0.2], np.float32)})
    path = m.save(tmp_path)
    assert path.suffix == ".safetensors"
    m2 = DiffusionModel.from_pretrained(tmp_path)
    sc = toy_scene(seed=4)
    a = m.propose(sc, guidance=False, seed=7, steps=3)
    b = m2.propose(sc, guidance=False, seed=7, steps=3)
    np.testing.assert_array_equal(a.ego, b.ego)
    np.testing.assert_array_equal(a.agents, b.agents)
    assert m2.info["note"] == "test"
    torch.testing.assert_close(m2.net.target_std, m.net.target_std)
    c = m.propose(sc, guidance=False, seed=8, steps=3)
    assert not np.allclose(a.ego, c.ego)  # the seed matters


def test_from_pretrained_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="diffusion_model.safetensors"):
        DiffusionModel.from_pretrained(tmp_path)


def test_shipped_weights_load():
    m = DiffusionModel.from_pretrained()
    assert m.net.num_parameters() <= 3_500_000
    assert m.info.get("steps", 0) > 0  # trained, not a random init
    pred = m.propose(toy_scene(seed=5), guidance=False)
    assert np.isfinite(pred.ego).all() and pred.source == "model"
    # a free road at 10 m/s: the plan should move forward, roughly along the lane
    assert 30.0 < pred.ego[-1, 0] < 140.0 and abs(pred.ego[-1, 1]) < 4.0


def test_tiny_training_run_reduces_loss():
    torch.manual_seed(0)
    scenes = [toy_scene(n_agents=2 + i % 5, seed=i, ego_speed=5.0 + i % 8) for i in range(24)]
    arr = md.featurize_all(scenes)
    net = JointModel(SMALL)
    net.set_stats(md.compute_stats(arr))
    sched = VPSchedule()
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3)
    fixed = md.batch_from(arr, np.arange(24))

    def eval_loss():
        with torch.no_grad():
            return float(diffusion_loss(net, sched, fixed, torch.Generator().manual_seed(5))[0])

    before = eval_loss()
    gen, rng = torch.Generator().manual_seed(0), np.random.default_rng(0)
    for _ in range(40):
        b = md.augment(md.batch_from(arr, rng.integers(0, 24, 16)), gen)
        loss, _ = diffusion_loss(net, sched, b, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = eval_loss()
    assert after < 0.5 * before, (before, after)


def test_augmentation_keeps_ego_at_origin_and_past_intact():
    arr = md.featurize_all([toy_scene(seed=i) for i in range(8)])
    b = md.batch_from(arr, np.arange(8))
    a = md.augment(b, torch.Generator().manual_seed(0), prob=1.0)
    torch.testing.assert_close(a["target"][:, 0, 0], torch.tensor([[0.0, 0, 1, 0]]).expand(8, 4),
                               atol=1e-5, rtol=0)
    assert not torch.allclose(a["target"][:, 0, 1:5], b["target"][:, 0, 1:5])
    # a rigid re-framing: distances between the other agents' current positions are unchanged
    d0 = torch.cdist(b["agents"][:, 1:4, -1, :2], b["agents"][:, 1:4, -1, :2])
    d1 = torch.cdist(a["agents"][:, 1:4, -1, :2], a["agents"][:, 1:4, -1, :2])
    torch.testing.assert_close(d0, d1, atol=1e-3, rtol=0)


def test_drop_outer_lane_removes_a_side_lane_and_its_vehicles():
    three = toy_scene(n_agents=12, seed=3, lane_ys=(-3.5, 0.0, 3.5))
    b = _batch([three, toy_scene(seed=1)])  # a three-lane and a two-lane road
    out = md.drop_outer_lane(b, torch.Generator().manual_seed(0), prob=1.0)
    assert int(out["lanes_mask"][0].sum()) == int(b["lanes_mask"][0].sum()) - 1 == 2
    for k in ("lanes_mask", "agents_mask", "target_mask"):  # two lanes: left alone
        assert torch.equal(out[k][1], b[k][1])
    kept = out["lanes"][0][out["lanes_mask"][0]][:, :, 1].mean(1)  # lateral offsets left
    assert (kept.abs() < 0.1).any()  # the ego's lane stays
    dropped = ({-3.5, 3.5} - {round(float(y), 1) for y in kept}).pop()
    y_now = b["agents"][0, :, -1, 1]
    was_there = b["agents_mask"][0] & ((y_now - dropped).abs() < 1.0)
    assert was_there.any() and not (out["agents_mask"][0] & was_there).any()
    assert torch.equal(out["agents_mask"][0], b["agents_mask"][0] & ~was_there)
    assert out["agents_mask"][0, 0] and torch.equal(out["target"], b["target"])
    k = b["target_mask"].shape[1]
    assert not out["target_mask"][0, :k][was_there[:k]].any()
    # emptied slots in between are kept (masked) when the padding is trimmed
    last = int(torch.nonzero(out["agents_mask"][0]).max()) + 1
    assert trim_padding(out)["agents"].shape[1] >= last


def test_smoothing_projection_keeps_polynomials_and_the_present():
    from diffusearch.model.sampler import smoothing_projection

    p = smoothing_projection(81, 4)
    tau = torch.linspace(0, 1, 81)
    poly = 3.0 + 2 * tau - 5 * tau**3 + tau**4
    torch.testing.assert_close(p @ poly, poly, atol=1e-4, rtol=0)
    noisy = poly + 0.3 * torch.randn(81, generator=torch.Generator().manual_seed(0))
    out = p @ noisy
    assert float(out[0]) == pytest.approx(float(noisy[0]), abs=1e-5)  # the present is kept
    assert float((out - poly)[1:].abs().mean()) < 0.5 * float((noisy - poly)[1:].abs().mean())


def test_truncate_lanes_cuts_windows_ahead_only():
    b = _batch([toy_scene(seed=1), toy_scene(seed=2)])
    m = b["lanes_mask"]
    out = md.truncate_lanes(b, torch.Generator().manual_seed(0), prob=1.0, min_keep=0.3)
    lanes, new = b["lanes"][m], out["lanes"][m]
    torch.testing.assert_close(new[:, 0], lanes[:, 0])  # the window start stays
    span = lambda x: torch.linalg.norm(x[:, -1, :2] - x[:, 0, :2], dim=-1)  # noqa: E731
    ratio = span(new) / span(lanes)
    assert (ratio < 1.0).all() and (ratio > 0.29).all()
    torch.testing.assert_close(new[..., 6:8].norm(dim=-1), torch.ones(new.shape[:2]))
    assert (out["lanes"][~m] == 0).all()
    same = md.truncate_lanes(b, torch.Generator().manual_seed(0), prob=0.0)
    torch.testing.assert_close(same["lanes"], b["lanes"])


def test_ship_writes_the_lineage_and_notes_into_the_card(tmp_path):
    from diffusearch.experiments.train import lineage, ship

    torch.manual_seed(0)
    root = DiffusionModel(JointModel(SMALL), info={"steps": 11, "train_scenes": 5, "lr": 1e-3,
                                                   "val": {"ego_ade_m": 3.0}})
    root.save(tmp_path / "root")
    child = DiffusionModel(root.net, info={"steps": 7, "train_scenes": 9, "lr": 2e-4,
                                           "init_from": str(tmp_path / "root"),
                                           "val": {"ego_ade_m": 2.0}})
    child.save(tmp_path / "run" / "last")
    (tmp_path / "notes.md").write_text("hand-written remark")
    dest = ship(tmp_path / "run", dest=tmp_path / "w1", checkpoint="last",
                notes=tmp_path / "notes.md")
    card = (dest / "MODEL_CARD.md").read_text()
    assert "| 1 | 5 | 11 |" in card and "| 2 | 9 | 7 |" in card
    assert card.rstrip().endswith("hand-written remark")
    shipped = DiffusionModel.from_pretrained(dest)
    assert [st["steps"] for st in lineage(shipped.info)] == [11, 7]
    # a stage trained from the shipped weights keeps the whole chain, even once the parent is gone
    grand = DiffusionModel(root.net, info={"steps": 3, "init_from": str(dest)})
    grand.save(tmp_path / "run2" / "best")
    chain = lineage(DiffusionModel.from_pretrained(tmp_path / "run2" / "best").info)
    assert [st["steps"] for st in chain] == [11, 7, 3]
    ship(tmp_path / "run2", dest=dest)
    assert [st["steps"] for st in lineage(DiffusionModel.from_pretrained(dest).info)] == [11, 7, 3]


def test_train_cli_runs_validates_and_continues_from_a_checkpoint(tmp_path):
    import json
    import shutil

    from diffusearch.cli import main
    from diffusearch.experiments.train import lineage

    common = ["--max-real", "0", "--max-val", "0", "--synthetic", "6", "--threads", "1",
              "--d-model", "32", "--dit-layers", "1", "--encoder-layers", "1",
              "--batch-size", "8", "--val-every-s", "2", "--no-progress"]
    a = tmp_path / "a"
    assert main(["train", "--minutes", "0.08", "--out", str(a), *common]) == 0
    hist = json.loads((a / "history.json").read_text())
    assert hist and all(np.isfinite(h["ego_ade_m"]) for h in hist)
    assert (a / "best" / "diffusion_model.safetensors").is_file()
    b = tmp_path / "b"
    b.mkdir()
    for f in ("cache_train.npz", "cache_val.npz"):
        shutil.copy(a / f, b / f)
    assert main(["train", "--minutes", "0.04", "--out", str(b), "--init-from", str(a / "last"),
                 "--truncate-lanes", "0.5", "--lr", "1e-4", *common]) == 0
    info = DiffusionModel.from_pretrained(b / "last").info
    assert info["init_from"] == str(a / "last") and info["truncate_lanes"] == 0.5
    assert [st.get("lr") for st in lineage(info)] == [5e-4, 1e-4]
