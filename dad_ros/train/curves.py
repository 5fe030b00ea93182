"""The training-curve figure: both losses and alpha over steps, validation recall per epoch."""

from __future__ import annotations

from pathlib import Path

from dad_ros.train.rundir import read_log
from dad_ros.util.figures import new_figure, save_figure


def plot_curves(log_path: str | Path, out_path: str | Path) -> Path:
    """Draw log.jsonl as a PNG (written atomically), like the paper's training-curve figure.

    Panels: the loss terms per step (triplet and alignment for DAD, MS loss for SALAD), alpha
    per step, and validation R@1 / R@5 per epoch when a validation part exists.
    """
    records = read_log(log_path)
    steps = [r for r in records if r.get('type') == 'step']
    epochs = [r for r in records if r.get('type') == 'epoch']
    loss_keys = [k for k in ('triplet', 'alignment', 'ms_loss') if any(k in r for r in steps)]
    fig = new_figure(figsize=(14, 3.8))
    axes = fig.subplots(1, 3)
    ax = axes[0]
    for key in loss_keys:
        xs = [r['step'] for r in steps if key in r]
        ax.plot(xs, [r[key] for r in steps if key in r], label=key, linewidth=1)
    ax.set_xlabel('step')
    ax.set_ylabel('loss')
    ax.set_title('losses')
    if loss_keys:
        ax.legend()
    ax = axes[1]
    ax.plot([r['step'] for r in steps], [r['alpha'] for r in steps], color='tab:green')
    ax.set_xlabel('step')
    ax.set_title('alpha (depth-token scale)')
    ax = axes[2]
    for key, style in (('val_R@1', 'o-'), ('val_R@5', 's--')):
        pts = [(r['epoch'], r[key]) for r in epochs if r.get(key) is not None]
        if pts:
            ax.plot(*zip(*pts, strict=True), style, label=key.replace('val_', ''))
    teacher = [r.get('teacher_val_R@1') for r in epochs if r.get('teacher_val_R@1') is not None]
    if teacher:
        ax.axhline(teacher[0], color='grey', linestyle=':', label='teacher R@1')
    ax.set_xlabel('epoch')
    ax.set_ylabel('%')
    ax.set_title('validation recall')
    if ax.lines:
        ax.legend()
    fig.tight_layout()
    return save_figure(fig, out_path, dpi=100)
