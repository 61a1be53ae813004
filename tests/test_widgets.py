"""minivitrl.learner.widgets: the live figures' fallback PNG and redraws, the attention weights they
show, the learning curve fed by `train`'s callback, and `train_live`, which continues an
interrupted run instead of deleting it (lessons 03-07)."""
import base64
import os
import signal
import threading
import time

import pytest
import torch

import minivitrl as mv
from minivitrl import widgets
from minivitrl.auxiliary import MAE
from minivitrl.experiment.runs import load_run

pytest.importorskip("ipywidgets")
WIDGET = "application/vnd.jupyter.widget-view+json"
# sac-state: no rendering, so a whole run takes seconds; checkpoints at steps 0, 125, 250.
FAST = dict(task="cartpole-swingup", method="sac-state", seed=2, steps=250, init_steps=100,
            eval_every=125, eval_episodes=1, batch_size=16, hidden_dim=64, device="cpu")


@pytest.fixture(scope="module")
def stack():
    gen = torch.Generator().manual_seed(0)
    return torch.randint(0, 256, (9, 100, 100), dtype=torch.uint8, generator=gen)


def test_a_live_figure_carries_its_first_state_as_png_and_redraws_when_a_control_moves(stack):
    live = widgets.crop_explorer(stack)
    bundle = live._repr_mimebundle_()
    assert WIDGET in bundle                                  # JupyterLab renders the widget
    first = base64.b64decode(bundle["image/png"])            # anything else shows this PNG
    assert first == live.image.value and first.startswith(b"\x89PNG")
    live.controls["dx"].value = 0
    assert live.image.value != first
    live.controls["dx"].value = 7 * 16 // 8                  # back to the first state: same drawing
    assert live.image.value == first


def test_mask_and_mae_viewers_leave_the_global_rng_as_they_found_it(stack):
    x = mv.center_crop(stack, 84)
    state = torch.get_rng_state()
    m = widgets.mask_explorer(x)
    m.controls["seed"].value = 5
    m.controls["ratio"].value = 0.5
    assert torch.equal(torch.get_rng_state(), state)
    enc, mae = mv.ViTEncoder(), MAE(49, 12, 9)
    state = torch.get_rng_state()
    v = widgets.mae_viewer(enc, mae, x[None].expand(3, -1, -1, -1))
    v.controls["sample"].value = 2
    assert torch.equal(torch.get_rng_state(), state)


def test_seeded_mask_is_random_masking_under_that_seed():
    torch.manual_seed(11)
    expected = mv.random_masking(1, 49, 0.5)
    got = widgets.seeded_mask(11, 49, 0.5)
    assert all(torch.equal(a, b) for a, b in zip(expected, got))
    assert int(got[1].sum()) == 49 - 24                       # int(49 * 0.5) = 24 kept


def test_attention_maps_are_the_weights_each_block_applies(stack):
    torch.manual_seed(0)
    vit = mv.ViTEncoder()
    x = mv.center_crop(stack, 84)[None]
    maps = widgets.attention_maps(vit, x)
    assert len(maps) == 4 and maps[0].shape == (1, 8, 49, 49)
    with torch.no_grad():
        z = vit.patch_embed(mv.patchify(x.float() / 255, 12)) + vit.pos_embed
        for block, weights in zip(vit.blocks, maps):
            assert torch.allclose(weights.sum(-1), torch.ones(1, 8, 49), atol=1e-6)
            u = block.norm1(z)
            v = block.attn.qkv(u).reshape(1, 49, 3, 8, 16)[:, :, 2].transpose(1, 2)
            mixed = block.attn.proj((weights @ v).transpose(1, 2).reshape(1, 49, 128))
            assert torch.allclose(mixed, block.attn(u), atol=1e-5)
            z = block(z)
        assert torch.allclose(z, vit.forward_tokens(x)[1][-1], atol=1e-5)
    viewer = widgets.attention_viewer(vit, x)
    first = viewer.image.value
    viewer.controls["head"].value = 3
    assert viewer.image.value != first


def test_the_curve_keeps_one_point_per_step_when_a_resumed_run_evaluates_again():
    curve = widgets.LiveCurve("t", steps=300)
    curve.rows = [{"step": s, "eval_mean": float(s), "eval_std": 1.0} for s in (0, 100, 200)]
    curve.handle = type("Handle", (), {"update": lambda self, image: None})()
    curve({"step": 100, "eval_mean": 7.0, "eval_std": 0.0})
    assert [r["step"] for r in curve.rows] == [0, 100] and curve.rows[-1]["eval_mean"] == 7.0


def test_train_calls_back_with_each_evaluation_row(tmp_path):
    rows = []
    run_dir = mv.train(mv.make_config("smoke", out=str(tmp_path / "run"), **FAST), progress=False,
                       callback=rows.append)
    logged = load_run(run_dir).eval
    assert [r["step"] for r in rows] == [0, 125, 250] == [r["step"] for r in logged]
    assert [r["eval_mean"] for r in rows] == pytest.approx([r["eval_mean"] for r in logged])


def interrupt_after_first_checkpoint(run_dir):
    """A real Ctrl-C (SIGINT to this process) once the run's first checkpoint exists."""
    def watch():
        while not (run_dir / "checkpoint.pt").exists():
            time.sleep(0.005)
        os.kill(os.getpid(), signal.SIGINT)
    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def test_train_live_continues_an_interrupted_run_and_loads_a_finished_one(tmp_path, capsys):
    cfg = mv.make_config("smoke", out=str(tmp_path / "run"), **{**FAST, "steps": 1000})
    watcher = interrupt_after_first_checkpoint(tmp_path / "run")
    with pytest.raises(widgets.Interrupted) as stopped:
        widgets.train_live(cfg)
    watcher.join()
    message = str(stopped.value)
    assert "run this cell again to continue" in message and "start_over" in message
    assert stopped.value._render_traceback_() == [message]    # Jupyter shows the message, no traceback
    first = load_run(cfg.out).eval[0]

    out = widgets.train_live(cfg)                             # continues: the step-0 evaluation is kept
    run = load_run(out)
    assert run.eval[0] == first and run.eval[-1]["step"] == 1000
    assert "continuing" in capsys.readouterr().out

    before = (out / "metrics.csv").read_bytes()
    widgets.train_live(cfg)                                   # finished: loaded, not retrained
    assert (out / "metrics.csv").read_bytes() == before
    assert "loaded, not retrained" in capsys.readouterr().out


def test_train_live_starts_again_a_run_stopped_before_its_first_checkpoint(tmp_path, capsys):
    cfg = mv.make_config("smoke", out=str(tmp_path / "run"), **FAST)

    def stop(row):
        raise KeyboardInterrupt                               # during the step-0 evaluation
    with pytest.raises(KeyboardInterrupt):
        mv.train(cfg, progress=False, callback=stop)
    assert (tmp_path / "run" / "metrics.csv").exists() and not (tmp_path / "run" / "checkpoint.pt").exists()
    out = widgets.train_live(cfg)
    assert "starting it again" in capsys.readouterr().out
    assert [r["step"] for r in load_run(out).eval] == [0, 125, 250]


def test_train_live_refuses_other_settings_and_start_over_deletes_only_runs(tmp_path, capsys):
    cfg = mv.make_config("smoke", out=str(tmp_path / "run"), **FAST)
    widgets.train_live(cfg)
    other = mv.make_config("smoke", out=str(tmp_path / "run"), **{**FAST, "seed": 3})
    with pytest.raises(ValueError, match=r"cannot change seed \(2 -> 3\).*start_over"):
        widgets.train_live(other)
    (tmp_path / "notes").mkdir()
    widgets.start_over(tmp_path / "notes")                    # not a run folder: kept
    assert (tmp_path / "notes").exists()
    widgets.start_over(cfg.out)
    assert not (tmp_path / "run").exists()
    assert "deleted" in capsys.readouterr().out
