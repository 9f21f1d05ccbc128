"""The training loop of the dual-head change network: configuration, validation, ``train``.

Examples come from :mod:`chamelion_cli.model.examples`, the loss from
:mod:`chamelion_cli.model.losses`; the chosen model is written in
:mod:`chamelion_cli.model.checkpoint` format and the resumable state with
:mod:`chamelion_cli.model.train_state`. Validation counts with the data contract's metrics
(:mod:`chamelion_cli.score.metrics`). The command-line runner with its progress display is
:mod:`chamelion_cli.commands.train`.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.errors import InputError
from chamelion_cli.io.write_errors import make_parent
from chamelion_cli.model.device import pick_device
from chamelion_cli.model.examples import Example, ExampleConfig, TrainData
from chamelion_cli.model.train_state import last_path, load_state, save_state, training_state
from chamelion_cli.score.metrics import MapCounts, ScanCounts, map_counts, scan_counts

__all__ = ["TrainConfig", "TrainResult", "train", "validate"]


@dataclass
class TrainConfig:
    """Options of ``chamelion train`` (the effective values are stored in the checkpoint)."""

    epochs: int = 10
    epoch_size: int = 0  # samples per epoch (0: every training sample once)
    lr: float = 2e-3
    weight_decay: float = 1e-4
    lr_gamma: float = 0.9  # per epoch
    alpha: float = 0.5  # weight of the confidence loss (the paper's 0.01 assumes 50 GPU epochs)
    class_weights: tuple[float, float, float] = (1.0, 4.0, 2.0)  # changed points are rare
    val_fraction: float = 0.1
    val_max: int = 16  # validate on at most this many of the held-out samples (0: all)
    seed: int = 0
    device: str = "auto"
    threads: int = 0  # torch CPU threads (0: leave torch's default)
    widths: tuple[int, ...] = (8, 16, 32, 64)
    decoder_convs: tuple[int, ...] | None = None  # per decoder stage; None: ChangeNetConfig's default
    init: str = ""  # start from this checkpoint's weights (fine-tuning); same architecture needed
    max_steps: int = 0  # stop after this many optimizer steps in total (0: no limit)
    max_minutes: float = 0.0  # stop this run after this much wall time (0: no limit)
    select: str = "best"  # which epoch's weights the model file holds: "best" validation score, or "last"
    tau_scan: float = 0.5  # thresholds for the validation metrics
    tau_map: float = 0.5
    example: ExampleConfig = field(default_factory=ExampleConfig)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        d = asdict(self)
        d["widths"] = list(self.widths)
        d["decoder_convs"] = None if self.decoder_convs is None else list(self.decoder_convs)
        d["class_weights"] = list(self.class_weights)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """The configuration :meth:`to_dict` wrote (lists back to tuples)."""
        d = dict(d)
        example: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in d.pop("example").items()
        }
        ex = ExampleConfig(**example)
        d["widths"] = tuple(d["widths"])
        # Runs saved before the option existed used residual blocks in every decoder stage.
        dc = d.get("decoder_convs", [2] * len(d["widths"]))
        d["decoder_convs"] = None if dc is None else tuple(dc)
        d["class_weights"] = tuple(d["class_weights"])
        return cls(**d, example=ex)


@dataclass
class TrainResult:
    """Summary of a training run."""

    output: Path
    steps: int
    epochs_done: int
    best: dict[str, float]
    history: list[dict[str, Any]]
    seconds: float


def _resumed_config(text: str, current: TrainConfig) -> TrainConfig:
    """The saved run's configuration, keeping this call's epoch / step / time limits and device."""
    return dataclasses.replace(
        TrainConfig.from_dict(json.loads(text)),
        epochs=current.epochs,
        max_steps=current.max_steps,
        max_minutes=current.max_minutes,
        device=current.device,
        threads=current.threads,
    )


def _forward(net: Any, ex: Example, voxel: float, device: Any) -> tuple[Any, Any]:
    from chamelion_cli.model.network import build_input

    inp = build_input(ex.scan_xyz, ex.map_xyz, voxel, device=device)
    return inp, net(inp)


def _defined(rate: float) -> float:
    # The metrics give NaN where a rate is undefined (no change in the samples); validation reports
    # 0 there, so that the score stays a number that ranks epochs and a valid JSON value.
    return 0.0 if math.isnan(rate) else rate


def validate(net: Any, data: TrainData, cfg: TrainConfig, device: Any) -> dict[str, float]:
    """Single-frame metrics on the validation samples (no augmentation, fixed crops).

    Scan: a point is a positive change where P(PC) > 0.5 and confidence < tau_scan (the pipeline's
    rule). Map: a point is removed where P(NC) > 0.5 and confidence > tau_map (one frame of the
    log-odds filter with the default prior). Counts are summed over the samples (micro average);
    a rate with nothing to count is 0.
    """
    import torch

    from chamelion_cli.model.sparse import release_workspace

    ecfg = dataclasses.replace(cfg.example, augment=False)
    scan, map_ = ScanCounts(), MapCounts()
    was_training = net.training
    net.eval()
    pairs = data.val[: cfg.val_max] if cfg.val_max > 0 else data.val
    # no_grad, not inference_mode: the engine's reusable work buffers must stay ordinary tensors,
    # or the training steps after validation write into inference tensors (much slower).
    with torch.no_grad():
        for k, pair in enumerate(pairs):
            ex = data.example(pair, ecfg, np.random.default_rng(k))
            if len(ex.scan_xyz) == 0 or len(ex.map_xyz) == 0:
                continue
            inp, out = _forward(net, ex, ecfg.voxel, device)
            probs = torch.softmax(out.logits.float(), 1)
            conf = out.confidence.float()
            s_p = probs[inp.scan_index].cpu().numpy()
            s_c = conf[inp.scan_index].cpu().numpy()
            m_p = probs[inp.map_index].cpu().numpy()
            m_c = conf[inp.map_index].cpu().numpy()
            changed = (s_p[:, 1] > 0.5) & (s_c < cfg.tau_scan)
            removed = (m_p[:, 2] > 0.5) & (m_c > cfg.tau_map)
            # The metrics take label codes: 1 = positive change on the scan, 2 = removed on the map.
            scan += scan_counts(ex.scan_labels, changed.astype(np.uint8))
            map_ += map_counts(ex.map_labels, np.where(removed, 2, 0))
    release_workspace()
    net.train(was_training)
    return {
        "iou_pc": _defined(scan.iou),
        "pr": _defined(map_.pr),
        "rr": _defined(map_.rr),
        "f1": _defined(map_.f1),
    }


def _new_network(cfg: TrainConfig, device: Any, fresh: bool) -> Any:
    """The network of ``cfg``'s architecture; from ``cfg.init``'s weights when ``fresh`` and set."""
    from chamelion_cli.model.checkpoint import load_checkpoint
    from chamelion_cli.model.network import ChangeNet, ChangeNetConfig

    w = tuple(cfg.widths)
    net_cfg = ChangeNetConfig(
        widths_down=w,
        widths_up=w[::-1],
        stem_width=w[0],
        voxel_size=cfg.example.voxel,
        decoder_convs=cfg.decoder_convs,
    )
    net = ChangeNet(net_cfg).to(device)
    if cfg.init and fresh:
        init_net, _ = load_checkpoint(cfg.init)
        if init_net.config != net_cfg:
            raise InputError(
                f"--init {cfg.init}: its architecture ({init_net.config.to_dict()}) differs from this run's"
                f" ({net_cfg.to_dict()}); give the same --voxel/--widths/--decoder-convs"
            )
        net.load_state_dict(init_net.state_dict())
    return net


def train(
    roots: Sequence[Path],
    output: Path,
    config: TrainConfig | None = None,
    resume: bool = False,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train a ChangeNet on the samples under ``roots``; write ``output`` (best) and ``*.last.pt``.

    ``output`` (with its ``.json``) is the best checkpoint by validation score (mean of IoU_PC and
    map F1), in :mod:`chamelion_cli.model.checkpoint` format. ``<stem>.last.pt`` holds the full
    training state (:mod:`chamelion_cli.model.train_state`) so ``resume=True`` continues where a
    run stopped: same step count, same data order. ``progress`` receives a dict after every step
    (step, epoch, loss, samples_per_s) and after every validation.
    """
    import torch

    from chamelion_cli.model.checkpoint import load_checkpoint, save_checkpoint
    from chamelion_cli.model.losses import LossConfig, change_loss

    cfg = config or TrainConfig()
    output = Path(output)
    if output.suffix != ".pt":
        raise InputError(f"the model path must end in .pt: {output}")
    make_parent(output)  # a file or a refusing folder in the way: one line, exit 2
    state_path = last_path(output)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    device = pick_device(cfg.device)

    saved: dict[str, Any] | None = None
    if resume:
        if not state_path.is_file():
            raise InputError(f"--resume: no training state at {state_path}")
        saved = load_state(state_path)
        cfg = _resumed_config(saved["config"], cfg)
    data = TrainData(roots, cfg.val_fraction, cfg.seed)
    torch.manual_seed(cfg.seed)
    net = _new_network(cfg, device, fresh=saved is None)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=cfg.lr_gamma)
    loss_cfg = LossConfig(alpha=cfg.alpha, class_weights=cfg.class_weights, tau_vox=cfg.example.voxel)
    step, epoch, history = 0, 0, []
    best: dict[str, Any] = {"score": -1.0}
    if saved is not None:
        net.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
        sched.load_state_dict(saved["scheduler"])
        step, epoch = int(saved["step"]), int(saved["epoch"])
        history = json.loads(saved["history"])
        best = json.loads(saved["best"])
    best_net: Any = None
    if saved is not None and output.is_file():
        best_net = load_checkpoint(output)[0]

    def state(in_epoch: int) -> dict[str, Any]:
        return training_state(
            net,
            opt,
            sched,
            step=step,
            epoch=epoch,
            in_epoch=in_epoch,
            history=history,
            best=best,
            config=cfg.to_dict(),
            loss_rng=gen.get_state(),
        )

    t_start = time.perf_counter()
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    if saved is not None and "loss_rng" in saved:
        gen.set_state(saved["loss_rng"])
    stop = False
    while epoch < cfg.epochs and not stop:
        # The data order of epoch e depends only on (seed, e): a resumed run sees the same order.
        rng = np.random.default_rng([cfg.seed, epoch])
        order = rng.permutation(len(data.train))
        if cfg.epoch_size > 0:
            order = order[: cfg.epoch_size]
        done_in_epoch = int(saved["in_epoch"]) if saved is not None and int(saved["epoch"]) == epoch else 0
        saved = None
        net.train()
        losses: list[float] = []
        t_epoch = time.perf_counter()
        for j in range(done_in_epoch, len(order)):
            ex_rng = np.random.default_rng([cfg.seed, epoch, j])
            ex = data.example(data.train[int(order[j])], cfg.example, ex_rng)
            if len(ex.scan_xyz) == 0 or len(ex.map_xyz) == 0:
                continue
            inp, out = _forward(net, ex, cfg.example.voxel, device)
            terms = change_loss(
                out,
                inp,
                ex.scan_labels,
                ex.map_labels,
                ex.scan_dist,
                ex.map_dist,
                loss_cfg,
                voxel=cfg.example.voxel,
                generator=gen,
            )
            opt.zero_grad(set_to_none=True)
            terms.total.backward()
            opt.step()
            step += 1
            losses.append(float(terms.total.detach()))
            if progress is not None:
                el = time.perf_counter() - t_epoch
                progress(
                    {
                        "event": "step",
                        "step": step,
                        "epoch": epoch,
                        "done": j + 1,
                        "total": len(order),
                        "loss": float(np.mean(losses[-20:])),
                        "cls": terms.cls,
                        "conf": terms.conf,
                        "samples_per_s": (j + 1 - done_in_epoch) / max(el, 1e-9),
                    }
                )
            out_of_time = cfg.max_minutes > 0 and (time.perf_counter() - t_start) > cfg.max_minutes * 60
            if (cfg.max_steps > 0 and step >= cfg.max_steps) or out_of_time:
                stop = True
                save_state(state_path, state(j + 1))
                break
        if stop:
            break
        sched.step()
        metrics = validate(net, data, cfg, device)
        score = 0.5 * (metrics["iou_pc"] + metrics["f1"])
        entry = {
            "epoch": epoch,
            "step": step,
            "loss": float(np.mean(losses)) if losses else None,
            **{k: round(v, 4) for k, v in metrics.items()},
            "score": round(score, 4),
            "seconds": round(time.perf_counter() - t_epoch, 1),
        }
        history.append(entry)
        epoch += 1
        summary = {"config": cfg.to_dict(), "data": data.describe(), "history": history, "steps": step}
        # "last": every epoch replaces the model (validation sets of a few composed samples are too
        # small to pick an epoch reliably; see docs/model-card.md, "How it was trained").
        if score > best["score"] or cfg.select == "last":
            best = {"score": score, "epoch": epoch - 1, "step": step, **metrics}
            best_net = copy.deepcopy(net).cpu()
        if best_net is not None:
            # Rewritten every epoch so the best model's metadata carries the whole history.
            save_checkpoint(output, best_net, {**summary, "best": best})
        save_state(state_path, state(0))
        if progress is not None:
            progress({"event": "epoch", **entry})
    if not output.is_file():
        # No completed epoch (a step or time limit hit first): the current weights are the best we have.
        metrics = validate(net, data, cfg, device)
        best = {"score": 0.5 * (metrics["iou_pc"] + metrics["f1"]), "epoch": epoch, "step": step, **metrics}
        save_checkpoint(
            output,
            net,
            {
                "config": cfg.to_dict(),
                "data": data.describe(),
                "history": history,
                "steps": step,
                "best": best,
            },
        )
    return TrainResult(output, step, epoch, best, history, time.perf_counter() - t_start)
