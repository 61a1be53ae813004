"""Lesson 10: frame sets, MAE pre-training, and RL runs that start from (or freeze) its trunk."""
import json

import numpy as np
import pytest
import torch

import minivitrl as mv
from minivitrl import frames as fr
from minivitrl import pretrain as pt
from minivitrl import widgets
from minivitrl.cli import main
from minivitrl.config import make_config
from minivitrl.errors import ConfigError, RunFolderError
from minivitrl.replay import ReplayBuffer
from minivitrl.experiment.runfolder import RunFolder

# A ViT small enough for CPU tests: 40x40 frames, 36x36 crops, 9 tokens of width 32.
TINY = dict(task="cartpole-swingup", method="vit", image_size=40, crop_size=36, patch_size=12, vit_dim=32,
            vit_depth=1, vit_heads=2, vit_mlp_dim=32, mae_decoder_dim=16, mae_decoder_depth=1,
            mae_decoder_heads=2, hidden_dim=32, feature_dim=16, batch_size=16, device="cpu")


def synthetic_frames(episodes=4, length=30, size=40, seed=0) -> fr.FrameSet:
    """Episodes of a bright square drifting over a dark gradient: structure MAE can learn."""
    g = np.random.default_rng(seed)
    frames, steps, numbers = [], [], []
    base = np.linspace(0, 80, size, dtype=np.float32)[None, :, None] * np.ones((3, 1, size), np.float32)
    for e in range(episodes):
        y, x = g.integers(0, size - 10, 2)
        for t in range(length):
            img = base.copy()
            yy, xx = (y + t) % (size - 10), (x + 2 * t) % (size - 10)
            img[:, yy:yy + 10, xx:xx + 10] = [[[230]], [[200]], [[40]]]
            frames.append(img.astype(np.uint8))
            steps.append(t)
            numbers.append(e)
    episode = torch.tensor(numbers)
    slots, held = fr.split_episodes(episode, 1)
    return fr.FrameSet(torch.from_numpy(np.stack(frames)), torch.tensor(steps), episode, slots, held,
                       {"task": "cartpole-swingup", "source": "synthetic", "frames": len(frames)})


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("pre") / "enc"
    cfg = make_config("smoke", **TINY)
    pt.pretrain(synthetic_frames(), out, steps=120, batch_size=16, lr=1e-3, log_every=40, cfg=cfg)
    return out


# ------------------------------------------------------------------ frame sets

def test_frames_and_stacks_are_what_the_pixel_env_shows():
    """collect runs a state env and renders it; the stacks it rebuilds equal the pixel env's
    observations after the same actions, reset stack (first frame thrice) included."""
    env = mv.make_env("cartpole-swingup", 7, pixels=False)
    fs = fr.collect("cartpole-swingup", fr.random_policy(env.action_dim, 3), 2, seed=7, image_size=32,
                    action_repeat=50)
    assert fs.info["frames"] == len(fs) == 2 * 21 and fs.info["returns"][0] >= 0
    assert fs.slots.tolist() == list(range(21)) and fs.held_out.tolist() == list(range(21, 42))
    pixel = mv.make_env("cartpole-swingup", 7, image_size=32, action_repeat=50)
    actions = np.random.default_rng(3)
    obs, _ = pixel.reset()
    assert torch.equal(fs.stacks(torch.tensor([0]))[0], torch.from_numpy(obs))
    for t in range(1, 21):
        obs, *_ = pixel.step(actions.uniform(-1, 1, env.action_dim))
        assert torch.equal(fs.stacks(torch.tensor([t]))[0], torch.from_numpy(obs)), t
    assert fs.stacks(torch.tensor([21, 22])).shape == (2, 9, 32, 32)  # stacks never cross episodes
    assert torch.equal(fs.stacks(torch.tensor([21]))[0, :3], fs.frames[21])


def test_frame_set_round_trips_and_a_foreign_file_is_refused(tmp_path):
    fs = synthetic_frames()
    back = fr.load_frames(fs.save(tmp_path / "set.pt"))
    for name in ("frames", "step_in_episode", "episode", "slots", "held_out"):
        assert torch.equal(getattr(back, name), getattr(fs, name))
    assert back.info == fs.info
    torch.save({"x": 1}, tmp_path / "other.pt")
    with pytest.raises(RunFolderError, match="not a minivitrl frame set"):
        fr.load_frames(tmp_path / "other.pt")


def test_mix_ratio_is_exact_and_never_draws_held_out_episodes():
    expert = torch.arange(10).repeat_interleave(20)   # 10 episodes of 20 frames
    random = torch.arange(8).repeat_interleave(30)
    for ratio, size in ((0.5, 100), (0.29, 100), (0.0, 60), (1.0, 60), (0.3, 7)):
        e, r = fr.mix_indices(expert, random, ratio, size, held_out=2, generator=torch.Generator().manual_seed(1))
        assert len(e) == round(ratio * size) and len(e) + len(r) == size
        assert len(set(e.tolist())) == len(e) and len(set(r.tolist())) == len(r)   # no frame twice
        assert expert[e].max() < 8 if len(e) else True                             # held out: 8, 9
        assert random[r].max() < 6 if len(r) else True                             # held out: 6, 7
    e, _ = fr.mix_indices(expert, random, 1.0, 160, held_out=2)                   # every training frame
    assert e.tolist() == list(range(160))
    with pytest.raises(ConfigError, match="needs 161 expert training frames; the expert set has 160"):
        fr.mix_indices(expert, random, 1.0, 161, held_out=2)
    with pytest.raises(ConfigError, match="ratio is the expert share"):
        fr.mix_indices(expert, random, 1.5, 10)


def test_mix_set_trains_on_both_sources_and_holds_out_both():
    a, b = synthetic_frames(seed=1), synthetic_frames(seed=2)
    m = fr.mix(a, b, ratio=0.25, seed=3)
    assert m.info["expert_frames"] == round(0.25 * 90) and m.info["random_frames"] == 90 - 22
    assert len(m.slots) == 90 and len(m.held_out) == 60
    assert torch.equal(m.stacks(m.held_out[:1]), a.stacks(a.held_out[:1]))
    assert torch.equal(m.stacks(m.held_out[-1:]), b.stacks(b.held_out[-1:]))
    assert not set(m.slots.tolist()) & set(m.held_out.tolist())


# ------------------------------------------------------------------ pre-training

def test_mae_loss_decreases_on_a_tiny_set(pretrained):
    rows = pt.read_loss(pretrained)
    assert [r["step"] for r in rows] == [0, 40, 80, 120]
    assert rows[-1]["held_out_loss"] < 0.8 * rows[0]["held_out_loss"]
    assert rows[-1]["train_loss"] < rows[1]["train_loss"]


def test_weights_round_trip_exactly_and_the_viewer_reads_them(pretrained):
    data = pt.read_encoder(pretrained)
    assert data["format"] == pt.ENCODER_FORMAT and not any(k.startswith(("fc.", "ln.")) for k in data["trunk"])
    encoder, mae, crops = pt.load_for_viewer(pretrained)
    assert all(torch.equal(v, data["trunk"][k]) for k, v in pt.trunk_state_dict(encoder).items())
    assert all(torch.equal(v, data["mae"][k]) for k, v in mae.state_dict().items())
    assert crops.dtype == torch.uint8 and crops.shape == (8, 9, 36, 36)
    viewer = widgets.mae_viewer(encoder, mae, crops)
    assert viewer.image.value[:4] == b"\x89PNG"


def test_pretrain_refuses_an_existing_encoder_and_bad_arguments(pretrained):
    cfg = make_config("smoke", **TINY)
    with pytest.raises(RunFolderError, match="already holds a pre-trained encoder"):
        pt.pretrain(synthetic_frames(), pretrained, steps=1, cfg=cfg)
    with pytest.raises(ConfigError, match="steps must be a positive integer, got 0"):
        pt.pretrain(synthetic_frames(), pretrained.parent / "x", steps=0, cfg=cfg)
    with pytest.raises(ConfigError, match=r"the frames are \(3, 40, 40\)"):
        pt.pretrain(synthetic_frames(), pretrained.parent / "y", steps=1, cfg=make_config("smoke"))


# ------------------------------------------------------------------ loading and freezing

def test_mismatched_keys_raise_naming_them(pretrained):
    trunk = pt.read_encoder(pretrained)["trunk"]
    encoder = mv.make_agent("vit", (9, 40, 40), 1, make_config("smoke", **TINY)).encoder
    missing = {k: v for k, v in trunk.items() if k != "blocks.0.attn.qkv.weight"}
    with pytest.raises(ConfigError, match="missing blocks.0.attn.qkv.weight; unexpected none"):
        pt.load_encoder_weights(encoder, missing)
    extra = {**trunk, "fc.weight": encoder.fc.weight, "decoder_embed.bias": torch.zeros(3)}
    with pytest.raises(ConfigError, match="missing none; unexpected decoder_embed.bias, fc.weight"):
        pt.load_encoder_weights(encoder, extra)
    wrong = {**trunk, "pos_embed": torch.zeros(1, 10, 32)}
    with pytest.raises(ConfigError, match=r"pos_embed has shape \(1, 10, 32\), the encoder's \(1, 9, 32\)"):
        pt.load_encoder_weights(encoder, wrong)
    with pytest.raises(ConfigError, match=r"another ViT: vit_dim 32 \(run: 64\)"):  # what train hands make_agent
        pt.pretrained_trunk(make_config("smoke", **{**TINY, "vit_dim": 64, "vit_heads": 2, "init_encoder": str(pretrained)}))


def _updates(agent, n=6):
    buffer = ReplayBuffer((3, 40, 40), 1, 200)
    g = np.random.default_rng(0)
    obs = g.integers(0, 256, (9, 40, 40), dtype=np.uint8)
    for t in range(60):
        nxt = g.integers(0, 256, (9, 40, 40), dtype=np.uint8)
        buffer.add(obs, g.uniform(-1, 1, 1), g.normal(), nxt, False, t == 59)
        obs = nxt
    for step in range(1, n + 1):
        agent.update(buffer.sample(16), step)


@pytest.mark.parametrize("method", ["vit", "vit-mae"])
def test_frozen_trunk_gets_no_step_and_its_target_stays_equal_while_heads_learn(pretrained, method):
    cfg = make_config("smoke", **{**TINY, "method": method, "init_encoder": str(pretrained), "encoder_mode": "frozen"})
    agent = mv.make_agent(method, (9, 40, 40), 1, cfg, trunk=pt.pretrained_trunk(cfg))  # as train builds it
    saved = pt.read_encoder(pretrained)["trunk"]
    owned = {id(p) for opt in agent.optimizers().values() for g in opt.param_groups for p in g["params"]}
    trunk = [p for n, p in agent.encoder.named_parameters() if not n.startswith(("fc.", "ln."))]
    assert not any(id(p) in owned for p in trunk) and id(agent.encoder.fc.weight) in owned
    heads = ("critic.q1.0.weight", "encoder.fc.weight", "encoder.ln.weight", "actor.mlp.0.weight",
             "actor_projection.0.weight")
    before = {n: p.detach().clone() for n, p in agent.named_parameters() if n in heads}
    _updates(agent)
    now = pt.trunk_state_dict(agent.encoder)
    assert all(torch.equal(now[k], saved[k]) for k in saved)
    target = pt.trunk_state_dict(agent.encoder_target)
    assert all(torch.equal(target[k], saved[k]) for k in saved)
    assert all(not torch.equal(p, before[n]) for n, p in agent.named_parameters() if n in heads)
    if method == "vit-mae":
        assert any(p.grad is not None for p in agent.aux.parameters())


def test_fine_tuned_trunk_starts_pretrained_learns_and_its_projection_starts_fresh(pretrained):
    cfg = make_config("smoke", **{**TINY, "init_encoder": str(pretrained)})
    torch.manual_seed(5)
    agent = mv.make_agent("vit", (9, 40, 40), 1, cfg, trunk=pt.pretrained_trunk(cfg))
    torch.manual_seed(5)
    scratch = mv.make_agent("vit", (9, 40, 40), 1, make_config("smoke", **TINY))
    saved = pt.read_encoder(pretrained)["trunk"]
    assert all(torch.equal(v, saved[k]) for k, v in pt.trunk_state_dict(agent.encoder).items())
    assert all(torch.equal(v, saved[k]) for k, v in pt.trunk_state_dict(agent.encoder_target).items())
    assert torch.equal(agent.encoder.fc.weight, scratch.encoder.fc.weight)   # projection not loaded
    _updates(agent)
    now = pt.trunk_state_dict(agent.encoder)
    assert not torch.equal(now["blocks.0.attn.qkv.weight"], saved["blocks.0.attn.qkv.weight"])


def test_config_checks_the_new_fields_and_old_run_folders_still_load(tmp_path):
    with pytest.raises(ConfigError, match="unknown encoder_mode 'half'; valid: train, frozen"):
        make_config("smoke", method="vit", encoder_mode="half")
    with pytest.raises(ConfigError, match="are for a ViT method .* got method rad"):
        make_config("smoke", method="rad", init_encoder="somewhere")
    cfg = make_config("smoke", out=str(tmp_path))
    data = cfg.to_dict()
    del data["init_encoder"], data["encoder_mode"]          # a run written before lesson 10
    (tmp_path / "config.json").write_text(json.dumps(data))
    assert RunFolder(tmp_path).config() == cfg


# ------------------------------------------------------------------ the command line

def test_cli_errors_are_one_line_with_exit_2(tmp_path, capsys, pretrained):
    assert main(["pretrain", "--task", "cartpole-swingup", "--data", "random", "--steps", "0",
                 "--out", str(tmp_path / "p"), "--frames", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "steps must be a positive integer, got 0" in err
    assert not (tmp_path / "f").exists()                      # refused before any frame was made
    assert main(["pretrain", "--task", "cartpole-swingup", "--data", "random", "--steps", "5",
                 "--out", str(pretrained)]) == 2
    assert "already holds a pre-trained encoder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["pretrain", "--task", "cartpole-swingup", "--data", "imagenet", "--steps", "5", "--out", "x"])
    assert exit_.value.code == 2 and "invalid choice: 'imagenet'" in capsys.readouterr().err
    assert main(["train", "--method", "vit", "--budget", "smoke", "--init-encoder", str(tmp_path / "none"),
                 "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no pre-trained encoder" in err and not (tmp_path / "run").exists()


def test_expert_frames_come_from_a_sac_state_run_and_sets_are_made_once(tmp_path):
    folder = tmp_path / "frames"
    expert = fr.make_frames("cartpole-swingup", "expert", folder, episodes=2, expert_steps=9, image_size=32)
    run = mv.load_run(folder / "expert-sac-state")
    assert run.config["method"] == "sac-state" and run.eval[-1]["step"] == 9
    assert expert.info["expert_eval_return"] == run.eval[-1]["eval_mean"] and len(expert) == 2 * 126
    act = fr.expert_policy(folder / "expert-sac-state")
    state = np.zeros(5, np.float32)
    assert np.array_equal(act(state), act(state))                         # the deterministic action
    stamp = (folder / "expert.pt").stat().st_mtime_ns
    again = fr.make_frames("cartpole-swingup", "expert", folder, episodes=2, expert_steps=9, image_size=32)
    assert torch.equal(again.frames, expert.frames) and (folder / "expert.pt").stat().st_mtime_ns == stamp
    mixed = fr.make_frames("cartpole-swingup", "mix", folder, episodes=2, image_size=32)
    assert mixed.info["expert_frames"] == 63 and mixed.info["random_frames"] == 63
    with pytest.raises(ConfigError, match="unknown frame source 'imagenet'; valid: random, expert, mix"):
        fr.make_frames("cartpole-swingup", "imagenet", folder)


# ------------------------------------------------------------------ shipped trunks (issue 18)

def _ship_tool():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "ship_encoder.py"
    spec = importlib.util.spec_from_file_location("ship_encoder", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_shipped_trunk_is_half_precision_and_shows_the_maps_of_the_fp32_one(pretrained, tmp_path, monkeypatch):
    ship = _ship_tool()
    # an RL run's critic trunk, from its last checkpoint
    run = tmp_path / "run"
    mv.train(make_config("smoke", **TINY, seed=3, out=str(run)), progress=False)
    ship.ship_rl(run, tmp_path / "rl")
    data = torch.load(tmp_path / "rl" / "encoder.pt", weights_only=True)
    assert data["format"] == pt.ENCODER_FORMAT and {v.dtype for v in data["trunk"].values()} == {torch.float16}
    encoder, info = pt.load_encoder(tmp_path / "rl")
    assert info["trained_by"] == "rl" and info["run"] == "run" and info["step"] == 200 and info["method"] == "vit"
    assert info["eval_mean"] == round(mv.load_run(run).eval[-1]["eval_mean"], 1)
    agent_trunk = {k.removeprefix("encoder."): v for k, v in RunFolder(run).checkpoint()["agent"].items()
                   if k.startswith("encoder.") and not k.startswith(("encoder.fc.", "encoder.ln."))}
    fp32, _ = pt.build(make_config("smoke", **TINY))
    pt.load_encoder_weights(fp32, agent_trunk)
    probe = ship.probe_frames("cartpole-swingup", make_config("smoke", **TINY))
    for a, b in zip(widgets.attention_maps(encoder, probe), widgets.attention_maps(fp32, probe)):
        assert (a - b).abs().max() <= ship.TOLERANCE and not torch.equal(a, b)  # rounded, within tolerance
    # a pre-training folder, decoder and held-out crops included
    ship.ship_mae(pretrained, tmp_path / "mae", "cartpole-swingup")
    enc16, mae16, crops16 = pt.load_for_viewer(tmp_path / "mae")
    enc32, mae32, crops32 = pt.load_for_viewer(pretrained)
    assert torch.equal(crops16, crops32) and pt.read_encoder(tmp_path / "mae")["info"]["trained_by"] == "mae"
    assert pt.held_out_loss(enc16, mae16, crops16) == pytest.approx(pt.held_out_loss(enc32, mae32, crops32), rel=0.01)
    # a refused ship is checked before it is written: what was shipped stays, and no draft is left
    shipped = (tmp_path / "mae" / "encoder.pt").read_bytes()
    monkeypatch.setattr(ship, "TOLERANCE", 0.0)
    with pytest.raises(SystemExit, match="not shipped"):
        ship.ship_mae(pretrained, tmp_path / "mae", "cartpole-swingup")
    assert (tmp_path / "mae" / "encoder.pt").read_bytes() == shipped and not (tmp_path / "mae.draft").exists()
    monkeypatch.undo()
    with pytest.raises(SystemExit, match="a rad run"):
        rad = tmp_path / "rad"
        mv.train(make_config("smoke", **{**TINY, "method": "rad"}, out=str(rad)), progress=False)
        ship.ship_rl(rad, tmp_path / "nope")
