"""Live figures for the lessons: an episode player, sliders over real frames, patches, masks,
attention and reconstructions, and a learning curve redrawn at each evaluation (lessons 01-07).

Every widget is displayed together with a PNG of its first state. JupyterLab renders the
widget; where no widget front end is attached (nbval, nbconvert, a notebook viewer on the
web) the PNG is what shows. Figures are drawn on matplotlib's Agg canvas, not with pyplot,
so nothing else is displayed.
"""
from __future__ import annotations

import base64
import io
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from ..errors import ConfigError, RunFolderError
from ..experiment.runfolder import RunFolder
from ..experiment.runs import load_run
from ..experiment.train import train
from ..experiment.video import Episode, check_frames, load_episode
from ..vit import patchify, random_masking, unpatchify


def png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def newest(stack: torch.Tensor):
    """(3k, H, W) uint8 or [0, 1] float stack -> its newest RGB frame, (H, W, 3) for imshow."""
    return torch.as_tensor(stack)[-3:].permute(1, 2, 0).numpy()


def panels(n: int, width: float = 2.6, title: str = "") -> tuple[Figure, list]:
    fig = Figure(figsize=(width * n, width + 0.5), layout="constrained")
    axes = list(fig.subplots(1, n)) if n > 1 else [fig.subplots()]
    for ax in axes:
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    return fig, axes


class Live:
    """`draw(**values) -> Figure`, redrawn each time one of the ipywidgets `controls` moves."""

    def __init__(self, draw, **controls):
        import ipywidgets as w

        self.draw, self.controls = draw, controls
        self.image = w.Image(format="png")
        self.box = w.VBox([w.HBox(list(controls.values())), self.image])
        for control in controls.values():
            control.observe(lambda _: self.redraw(), names="value")
        self.redraw()

    def redraw(self) -> None:
        self.image.value = png(self.draw(**{k: c.value for k, c in self.controls.items()}))

    def _repr_mimebundle_(self, **kwargs):
        data = self.box._repr_mimebundle_(**kwargs)
        data["image/png"] = base64.b64encode(self.image.value).decode()  # no widget front end
        data["text/plain"] = f"live figure ({', '.join(self.controls)}); its first state is the PNG"
        return data


def slider(description: str, low: int, high: int, value: int, step=1):
    import ipywidgets as w

    kind = w.FloatSlider if isinstance(step, float) else w.IntSlider
    return kind(value=value, min=low, max=high, step=step, description=description,
                continuous_update=False, style={"description_width": "initial"})


def crop_explorer(obs, size: int = 84) -> Live:
    """Lesson 03: offset sliders over a real stack; the 84x84 window drawn on the render,
    and the crop itself (all 9 channels share the offset; the newest frame is shown)."""
    obs = torch.as_tensor(obs)
    h, w = obs.shape[-2:]

    def draw(dy, dx):
        fig, (a, b) = panels(2, 3.2, f"offset (dy, dx) = ({dy}, {dx}) of {(h - size + 1) * (w - size + 1)} possible")
        a.imshow(newest(obs), interpolation="nearest")
        a.add_patch(Rectangle(((w - size) / 2 - .5, (h - size) / 2 - .5), size, size, fill=False,
                              color="white", ls="--", lw=1))
        a.add_patch(Rectangle((dx - .5, dy - .5), size, size, fill=False, color="red", lw=2))
        a.set_title(f"{h}x{w} render (dashed: the centre crop)", fontsize=9)
        b.imshow(newest(obs[:, dy:dy + size, dx:dx + size]), interpolation="nearest")
        b.set_title(f"the {size}x{size} crop", fontsize=9)
        return fig

    return Live(draw, dy=slider("dy (row)", 0, h - size, (h - size) // 8),
                dx=slider("dx (column)", 0, w - size, 7 * (w - size) // 8))


def picture(patches: torch.Tensor, patch: int, mask=None, fill=None):
    """(N, D) patches of one stack -> its newest frame for imshow; masked patches set to `fill`."""
    if mask is not None:
        patches = torch.where(mask[:, None], torch.full_like(patches, fill), patches)
    return newest(unpatchify(patches[None], patch)[0])


def seeded_mask(seed: int, n: int, ratio: float):
    """`random_masking` for one sample under its own seed, leaving torch's global RNG as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        ids_keep, mask, ids_restore = random_masking(1, n, ratio)
    return ids_keep, mask, ids_restore


def mask_explorer(stack, patch: int = 12) -> Live:
    """Lesson 06: mask ratio and seed -> the patches MAE's encoder sees of a real stack, in
    place and as the token sequence `ids_keep` hands it (shuffled order)."""
    p = patchify(torch.as_tensor(stack)[None, -3:], patch)[0]         # (N, patch*patch*3)
    n = len(p)

    def draw(ratio, seed):
        ids_keep, mask, _ = seeded_mask(seed, n, ratio)
        fig, axes = panels(3, 3.0, f"mask ratio {ratio:.2f}: {n - int(mask.sum())} of {n} patches "
                                   f"visible = int({n} * (1 - {ratio:.2f})), seed {seed}")
        axes[0].imshow(picture(p, patch), interpolation="nearest")
        axes[0].set_title("the stack's newest frame", fontsize=9)
        axes[1].imshow(picture(p, patch, mask[0], 200), interpolation="nearest")
        axes[1].set_title("visible patches (grey: masked)", fontsize=9)
        seq = p[ids_keep[0]].view(-1, patch, patch, 3)                # the encoder's input tokens
        cols = 4
        rows = -(-len(seq) // cols) if len(seq) else 1
        grid = torch.full((rows * (patch + 2), cols * (patch + 2), 3), 255, dtype=p.dtype)
        for i, tile in enumerate(seq):
            r, c = divmod(i, cols)
            grid[r * (patch + 2): r * (patch + 2) + patch, c * (patch + 2): c * (patch + 2) + patch] = tile
        axes[2].imshow(grid.numpy(), interpolation="nearest")
        axes[2].set_title(f"the encoder's {len(seq)} tokens (ids_keep order)", fontsize=9)
        return fig

    return Live(draw, ratio=slider("mask ratio", 0.0, 0.95, 0.75, step=0.05),
                seed=slider("seed", 0, 99, 1))


def attention_maps(vit, obs: torch.Tensor) -> list[torch.Tensor]:
    """Each block's attention weights softmax(q k^T / sqrt(d_head)), (B, heads, N, N),
    recomputed from its own `qkv` Linear on the block's normalised input (lesson 06)."""
    maps = []
    with torch.no_grad():
        z = vit.patch_embed(patchify(obs.float() / 255, vit.patch_size)) + vit.pos_embed
        for block in vit.blocks:
            a, (b, n, d) = block.attn, z.shape
            q, k, _ = a.qkv(block.norm1(z)).reshape(b, n, 3, a.heads, d // a.heads).permute(2, 0, 3, 1, 4)
            maps.append((q @ k.transpose(-2, -1) / (d // a.heads) ** 0.5).softmax(dim=-1))
            z = block(z)
    return maps


def attention_viewer(vit, obs, query: int = 24) -> Live:
    """Lessons 06-07: block, head and query patch -> that token's attention over the frame
    of `obs`, one uint8 stack (1, C, 84, 84)."""
    import ipywidgets as w

    maps = attention_maps(vit, obs)
    heads, n = maps[0].shape[1], maps[0].shape[-1]
    side, patch = round(n ** 0.5), vit.patch_size

    def draw(block, head, query):
        row = maps[block - 1][0, :, query]                             # (heads, N)
        weights = (row.mean(0) if head < 0 else row[head]).view(side, side)
        fig, (a, b) = panels(2, 3.2, f"block {block}, {'mean of the heads' if head < 0 else f'head {head}'}, "
                                     f"query token {query}: max weight {weights.max():.3f} (uniform 1/{n} = {1 / n:.3f})")
        for ax in (a, b):
            ax.imshow(newest(obs[0]), interpolation="nearest")
        r, c = divmod(query, side)
        a.add_patch(Rectangle((c * patch - .5, r * patch - .5), patch, patch, fill=False, color="red", lw=2))
        a.set_title("query patch", fontsize=9)
        big = weights.repeat_interleave(patch, 0).repeat_interleave(patch, 1)
        im = b.imshow(big.numpy(), cmap="magma", alpha=0.75, vmin=0, vmax=max(3 / n, float(weights.max())))
        fig.colorbar(im, ax=b, fraction=0.046, pad=0.02)
        b.set_title("its attention weights", fontsize=9)
        return fig

    head = w.Dropdown(options=[("mean", -1)] + [(str(h), h) for h in range(heads)], value=-1, description="head")
    return Live(draw, block=slider("block", 1, len(maps), 1), head=head,
                query=slider("query token", 0, n - 1, query))


def mae_viewer(encoder, mae, obs, ratio: float = 0.75) -> Live:
    """Lesson 07: sample and mask seed -> input, masked input, target, MAE's reconstruction.

    The decoder predicts per-patch normalised pixels; as in MAE's figures, the last panel
    puts each prediction back on the true patch's mean and std and keeps the visible patches.
    """
    obs, patch = torch.as_tensor(obs), mae.patch_size

    def draw(sample, seed):
        x = obs[sample:sample + 1]
        pix = patchify(x.float() / 255, patch)[0]                      # (N, D) in [0, 1]
        ids_keep, mask, ids_restore = seeded_mask(seed, len(pix), ratio)
        with torch.no_grad():
            pred = mae.forward_decoder(encoder.forward_tokens(x, ids_keep=ids_keep)[0], ids_restore)[0]
        target = mae.target(x)[0]
        mean, std = pix.mean(-1, keepdim=True), (pix.var(-1, keepdim=True, correction=0) + 1e-6).sqrt()
        pasted = torch.where(mask[0, :, None], pred * std + mean, pix).clamp(0, 1)
        err = (pred - target).pow(2).mean(-1)[mask[0]].mean()
        zero = target.pow(2).mean(-1)[mask[0]].mean()
        fig, axes = panels(5, 2.3, f"sample {sample}, seed {seed}: loss on the {int(mask.sum())} masked "
                                   f"patches {err:.3f} (predicting 0: {zero:.3f})")
        shown = lambda t: ((t.clamp(-2, 2) + 2) / 4)                    # normalised -> [0, 1]
        for ax, image, title in zip(axes, (picture(pix, patch), picture(pix, patch, mask[0], 0.8),
                                           picture(shown(target), patch), picture(shown(pred), patch),
                                           picture(pasted, patch)),
                                    ("input", "masked input", "target (patches normalised)",
                                     "prediction (normalised)", "on true mean/std + visible")):
            ax.imshow(image, interpolation="nearest")
            ax.set_title(title, fontsize=9)
        return fig

    return Live(draw, sample=slider("sample", 0, len(obs) - 1, 0), seed=slider("mask seed", 0, 99, 1))


class LiveCurve:
    """`train`'s callback: the evaluation curve, redrawn in place at each evaluation.

    It updates one display (IPython's display_id), so it needs no widget front end: nbconvert
    keeps the last drawing.
    """

    def __init__(self, title: str, rows=(), steps: int | None = None):
        self.title, self.rows, self.steps, self.handle = title, list(rows), steps, None

    def __call__(self, row: dict) -> None:
        self.rows = [r for r in self.rows if r["step"] < row["step"]] + [row]  # a resume re-evaluates
        self.show()

    def show(self) -> None:
        from IPython.display import Image, display

        image = Image(png(self.figure()))
        if self.handle is None:
            self.handle = display(image, display_id=True)
        else:
            self.handle.update(image)

    def figure(self) -> Figure:
        fig = Figure(figsize=(6, 3), layout="constrained")
        ax = fig.subplots()
        steps = [r["step"] for r in self.rows]
        mean = [r["eval_mean"] for r in self.rows]
        std = [r["eval_std"] for r in self.rows]
        ax.plot(steps, mean, marker="o")
        ax.fill_between(steps, [m - s for m, s in zip(mean, std)], [m + s for m, s in zip(mean, std)], alpha=0.2)
        ax.set(xlabel="agent steps", ylabel="evaluation return", xlim=(0, max([self.steps or 0, *steps]) * 1.02 + 1))
        ax.set_title(f"{self.title}: {mean[-1]:.1f} at step {steps[-1]:,}", fontsize=9)
        ax.grid(alpha=0.3)
        return fig


class Interrupted(KeyboardInterrupt):
    """A stopped training cell: the message alone says what to do, without a traceback."""

    def _render_traceback_(self):
        return [str(self)]


def start_over(out) -> None:
    """Delete the run folder `out`, so that the next `train_live` trains from scratch."""
    out = Path(out)
    if not (out / "config.json").exists():
        print(f"{out} holds no run: nothing to delete")
        return
    shutil.rmtree(out)
    print(f"deleted {out}")


def train_live(cfg) -> Path:
    """`train(cfg)` for a notebook cell (lessons 04-05): the progress bar with the last
    evaluation, a learning curve redrawn at each evaluation, and a run that continues from
    its last checkpoint when the cell runs again (a finished run is loaded, not retrained).
    What the folder holds and which settings may change are RunFolder's rules, as for
    `train --resume`.
    """
    out, started = Path(cfg.out), time.perf_counter()
    folder = RunFolder(out)
    state = folder.state()
    previous = None
    if state.name == "foreign":
        raise RunFolderError(state.detail)
    if state.name in ("resumable", "done"):
        try:
            folder.changes(cfg)
        except RunFolderError as exc:
            raise RunFolderError(f"{exc}; or call mv.widgets.start_over({str(out)!r}) to delete the run, "
                                 f"or choose another out") from None
        previous = load_run(out)
        if state.step >= cfg.steps:
            print(f"{out} holds the finished run ({cfg.steps:,} agent steps, "
                  f"{previous.eval[-1]['wall_time'] / 60:.1f} min of training): loaded, not retrained")
            LiveCurve(previous.label, previous.eval, cfg.steps).show()
            return out
        print(f"continuing {out} from its last checkpoint (agent step {state.step:,})")
    elif state.name == "restartable":  # stopped before its first checkpoint: nothing to keep
        print(f"{out} stopped before its first checkpoint: starting it again")
    curve = LiveCurve(f"{cfg.method} {cfg.task} s{cfg.seed}", previous.eval if previous else (), cfg.steps)
    if curve.rows:
        curve.show()  # the evaluations so far, until the next one
    try:
        train(cfg, resume=previous is not None, callback=curve)
    except KeyboardInterrupt:
        if not folder.checkpoint_path.exists():
            raise Interrupted("Interrupted before the run's first checkpoint (written after its first "
                              "evaluation): nothing to continue yet; run this cell again to start it.") from None
        raise Interrupted(
            f"Interrupted. {out} keeps its checkpoint from the last evaluation (agent step "
            f"{folder.checkpoint(mmap=True)['step']:,} of {cfg.steps:,}): run this cell again to continue from there, or call "
            f"mv.widgets.start_over({str(out)!r}) to delete the run and train from scratch.") from None
    print(f"trained {cfg.steps:,} agent steps; this cell took {(time.perf_counter() - started) / 60:.1f} min")
    return out


class EpisodePlayer(Live):
    """Play and scrub one episode (issue 18; lesson 01): the frame the agent saw at step t,
    and under it the reward and action traces with a cursor at t.

    The Play button steps the slider at the env's control rate. Matplotlib draws the traces
    once; each step pastes its frame and the cursor into that drawing and encodes the PNG
    (milliseconds, where redrawing the figure took 300 ms of CPU here: too slow to play at
    12.5 frames a second). Each step's PNG is kept, so a replay or a scrub back is free."""

    def __init__(self, frames, rewards, actions, step_seconds: float = 0.1, title: str = ""):
        import ipywidgets as w

        frames = check_frames(frames)
        rewards = np.asarray(rewards, np.float64).reshape(-1)
        actions = np.asarray(actions, np.float64).reshape(len(actions), -1)
        if not len(frames) == len(rewards) == len(actions):
            raise ConfigError(f"frames, rewards and actions need one entry per agent step, got "
                              f"{len(frames)}, {len(rewards)} and {len(actions)}")
        self.frames, self.rewards, self.drawn = frames, rewards, {}
        self.returns = np.cumsum(rewards)
        self._background(title, actions)
        step = w.IntSlider(value=0, min=0, max=len(frames) - 1, description="agent step",
                           continuous_update=True, style={"description_width": "initial"})
        self.play = w.Play(value=0, min=0, max=len(frames) - 1,
                           interval=max(10, round(step_seconds * 1000)), description="play")
        w.link((self.play, "value"), (step, "value"))  # in the kernel: works with any front end
        self.label = w.HTML()
        super().__init__(self.draw_step, step=step)
        self.box.children = (w.HBox([self.play, step, self.label]), self.image)

    def _background(self, title: str, actions) -> None:
        """Draw the figure once without frame and cursor; keep its pixels and where the
        frame and the cursor go in them."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        fig = Figure(figsize=(3.6, 5.0), dpi=100, layout="constrained")
        top, mid, low = fig.subplots(3, 1, height_ratios=[2.4, 1, 1])
        picture = top.imshow(np.zeros_like(self.frames[0]), interpolation="nearest")
        top.axis("off")
        top.set_title(f"{title + ': ' if title else ''}{len(self.frames)} agent steps, "
                      f"return {self.returns[-1]:.1f}", fontsize=8)
        t = np.arange(len(self.rewards))
        mid.plot(t, self.rewards, lw=1)
        mid.set_ylabel("reward", fontsize=8)
        for i in range(actions.shape[1]):
            low.plot(t, actions[:, i], lw=1, label=f"a[{i}]")
        low.set(ylim=(-1.05, 1.05), xlabel="agent step")
        low.set_ylabel("action", fontsize=8)
        if actions.shape[1] > 1:
            low.legend(fontsize=6, ncol=min(6, actions.shape[1]), loc="upper right")
        for ax in (mid, low):
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        canvas = FigureCanvasAgg(fig)
        canvas.draw()
        self.pixels = np.asarray(canvas.buffer_rgba())[..., :3].copy()
        height = self.pixels.shape[0]

        def rows_cols(box):  # display coordinates (origin bottom left) -> array slices
            return slice(round(height - box.y1), round(height - box.y0)), slice(round(box.x0), round(box.x1))

        self.frame_at = rows_cols(picture.get_window_extent())
        self.cursor_rows = [rows_cols(ax.get_window_extent())[0] for ax in (mid, low)]
        self.cursor_x = mid.transData.transform(np.stack([t, t], 1))[:, 0].round().astype(int)

    def draw_step(self, step: int):
        """The picture at agent step `step`, (H, W, 3) uint8: the frame scaled to its place
        (nearest pixel), a red cursor on both traces."""

        out = self.pixels.copy()
        rows, cols = self.frame_at
        h, w = rows.stop - rows.start, cols.stop - cols.start
        frame = self.frames[step]
        out[rows, cols] = frame[np.arange(h) * frame.shape[0] // h][:, np.arange(w) * frame.shape[1] // w]
        x = self.cursor_x[step]
        for r in self.cursor_rows:
            out[r, x - 1:x + 1] = (214, 39, 40)
        return out

    def redraw(self) -> None:
        from PIL import Image

        step = self.controls["step"].value
        if step not in self.drawn:
            buf = io.BytesIO()
            Image.fromarray(self.draw_step(step)).save(buf, format="png")
            self.drawn[step] = buf.getvalue()
        self.image.value = self.drawn[step]
        self.label.value = (f"step {step} of {len(self.frames)}: reward {self.rewards[step]:.2f}, "
                            f"return so far {self.returns[step]:.1f}")

    def _repr_mimebundle_(self, **kwargs):
        data = super()._repr_mimebundle_(**kwargs)
        data["text/plain"] = f"episode player ({len(self.frames)} agent steps); its first frame is the PNG"
        return data


def episode_player(episode, rewards=None, actions=None, step_seconds: float = 0.1,
                   title: str = "") -> EpisodePlayer:
    """An `EpisodePlayer` of a recorded episode (`video.record_episode`), of a kept one (the
    path of a GIF `video.save_episode` wrote, e.g. a shipped run's watch.gif), or of arrays:
    frames (T, H, W, 3) uint8, rewards (T,), actions (T, A)."""
    if isinstance(episode, (str, Path)):
        episode = load_episode(episode)
    if isinstance(episode, Episode):
        if episode.frames is None:
            raise ConfigError("this episode was recorded with frames=False: record it with frames=True")
        return EpisodePlayer(episode.frames, episode.rewards, episode.actions, episode.step_seconds, title)
    if rewards is None or actions is None:
        raise ConfigError("give a recorded Episode, or frames together with rewards= and actions=")
    return EpisodePlayer(episode, rewards, actions, step_seconds, title)


class Row:
    """Live figures side by side, wrapping to the next line where the page is narrow (lesson
    05: the untrained, trained and random policies); without a widget front end, their first
    states side by side in one PNG."""

    def __init__(self, *figures: Live):
        import ipywidgets as w

        self.figures = figures
        self.box = w.HBox([f.box for f in figures], layout=w.Layout(flex_flow="row wrap"))

    def _repr_mimebundle_(self, **kwargs):
        from PIL import Image

        images = [Image.open(io.BytesIO(f.image.value)).convert("RGB") for f in self.figures]
        row = Image.new("RGB", (sum(i.width for i in images), max(i.height for i in images)), "white")
        for i, image in enumerate(images):
            row.paste(image, (sum(j.width for j in images[:i]), 0))
        buf = io.BytesIO()
        row.save(buf, format="PNG")
        data = self.box._repr_mimebundle_(**kwargs)
        data["image/png"] = base64.b64encode(buf.getvalue()).decode()
        data["text/plain"] = f"{len(self.figures)} live figures side by side; their first states are the PNG"
        return data
