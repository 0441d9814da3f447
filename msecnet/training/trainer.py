"""The training loop of MSECNet in the authors' configuration (MSECNET.md §4): AdamW (lr 2e-3, weight
decay 1e-4), cosine annealing per epoch to 2e-5, global batch 128, 32 000 centres per epoch.

One process or DDP under torchrun (WORLD_SIZE set): the global batch is split across ranks, BatchNorm
statistics stay per GPU unless `sync_bn`, and rank 0 alone logs and writes checkpoints. A run stops
cleanly at `max_steps` (total steps) or `time_limit` (minutes of this invocation) and `resume`
continues it exactly: the same weights as a run that was never interrupted."""
import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Optional

import torch
import torch.distributed as dist

from .. import ops
from ..data import pcpnet
from ..model import MSECNet, MSECNetConfig, normal_loss
from ..ops._checks import is_integer, is_real
from ..patches import PATCH_SIZE
from ..utils import progress, progress_write
from . import checkpoint as ckpt
from .dataset import CENTERS_PER_EPOCH, TRAIN_LIST, VAL_LIST, EpochSampler, PackedClouds, ValidationSet, check_held_out

PRECISIONS = ("fp32", "tf32", "bf16")
# Options that define the experiment: a resumed run must keep them (the rest may change, e.g. the
# device, the budget or the data directory's location on a new machine).
PROTOCOL_KEYS = ("epochs", "batch_size", "d_fused", "patch_size", "centers_per_epoch", "lr", "lr_min",
                 "weight_decay", "train_list", "val_list", "val_patches", "seed", "model_options")

RESUME_ONLY_KEYS = ("optimizer", "scheduler", "sampler", "rng", "epoch_loss")


@dataclass
class TrainConfig:
    data_dir: str
    out: str
    epochs: int = 150
    batch_size: int = 128                 # global, over all ranks
    d_fused: int = 512
    patch_size: int = PATCH_SIZE
    centers_per_epoch: int = CENTERS_PER_EPOCH
    lr: float = 2e-3
    lr_min: float = 2e-5
    weight_decay: float = 1e-4
    precision: str = "fp32"
    device: Optional[str] = None          # None: cuda when available (cuda:LOCAL_RANK under DDP)
    train_list: str = TRAIN_LIST
    val_list: Optional[str] = None        # None: VAL_LIST when the data has it; "" disables validation
    val_patches: int = 2048
    max_steps: Optional[int] = None       # stop once the run has made this many optimizer steps in all
    time_limit: Optional[float] = None    # minutes for this invocation, then checkpoint and stop
    checkpoint_minutes: float = 5.0
    sync_bn: bool = False
    backend: str = "native"
    # torch.compile the training steps (not validation); None: on CUDA with our kernels, where it measured
    # 49.9 ms a d512 bf16 step against 61.3 eager on an H100
    compile: Optional[bool] = None
    seed: int = 0
    log_every: int = 25
    shard_bytes: int = ckpt.MAX_SHARD_BYTES
    model_options: dict = field(default_factory=dict)  # further MSECNetConfig fields (ablations)
    show_progress: Optional[bool] = None

    def __post_init__(self):
        # refused here, before any data loads: zero or negative counts otherwise train nothing and report
        # "done", or fail deep in the loop (a zero batch, a modulo by log_every, an empty validation set)
        for name in ("epochs", "batch_size", "d_fused", "patch_size", "centers_per_epoch", "val_patches",
                     "log_every", "max_steps"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{name} (--{name.replace('_', '-')}) must be a positive integer, got {value!r}")
        # torch.Generator keeps 64 bits, and the sampler's streams are seed * 1 000 003 + epoch
        if not is_integer(self.seed) or not 0 <= self.seed < 2 ** 32:
            raise ValueError(f"seed (--seed) must be an integer in [0, 2**32), got {self.seed!r}")
        self.seed = int(self.seed)
        self.data_dir = os.path.abspath(self.data_dir)  # the model card names the data wherever it is exported
        for name in ("time_limit", "checkpoint_minutes"):  # minutes (0: at once); NaN would never be reached
            value = getattr(self, name)
            if value is None:
                continue
            if not is_real(value) or math.isnan(value) or value < 0:
                raise ValueError(f"{name} (--{name.replace('_', '-')}) must be a number of minutes >= 0, "
                                 f"got {value!r}")
            setattr(self, name, float(value))

    def model_config(self):
        return MSECNetConfig(**dict(self.model_options, d_fused=self.d_fused))


def precision_context(precision, device):
    """Set the TF32 switches for `precision` and return a factory of its autocast context."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "bf16" and device.type != "cuda":
        raise ValueError("bf16 autocast needs a CUDA device (the CPU kernels take float32/float64); use "
                         "--precision fp32 on the CPU")
    tf32 = precision != "fp32"
    torch.backends.cuda.matmul.allow_tf32 = tf32
    torch.backends.cudnn.allow_tf32 = tf32
    if precision == "bf16":
        return lambda: torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext


def check_backend(backend, device):
    """Select the ops backend, failing early and clearly when the kernels for `device` are missing."""
    ops.set_backend(backend)
    if backend != "native":
        return
    from ..ops import _lib
    key = "CUDA" if device.type == "cuda" else "CPU"
    if _lib._LOAD_ERROR is not None or not torch._C._dispatch_has_kernel_for_dispatch_key("msecnet::knn", key):
        raise RuntimeError(f"this build of msecnet has no {key} kernels; build the extension "
                           "(pip install --no-build-isolation .) or pass --backend reference")


def train_step(model, optimizer, xyz, gt, autocast):
    """One optimizer step on a batch of patches; returns the (detached) loss."""
    optimizer.zero_grad(set_to_none=True)
    with autocast():
        pred = model(xyz)
    loss = normal_loss(pred.float(), gt)
    loss.backward()
    optimizer.step()
    return loss.detach()


def _memory_mb(device):
    return round(torch.cuda.max_memory_allocated(device) / 2**20, 1) if device.type == "cuda" else None


class Trainer:
    def __init__(self, config, resume=False):
        self.config = cfg = config
        self.world_size = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.distributed = self.world_size > 1
        self.device = self._setup_device()
        self.is_main = self.rank == 0
        if cfg.sync_bn and self.distributed and self.device.type != "cuda":
            raise ValueError("--sync-bn needs CUDA devices; on the CPU BatchNorm statistics stay per process")
        check_backend(cfg.backend, self.device)
        self.autocast = precision_context(cfg.precision, self.device)
        self.run_dir = cfg.out
        self.log_path = os.path.join(cfg.out, "log.jsonl")
        self.ckpt_dir = os.path.join(cfg.out, "checkpoints")
        last = os.path.join(self.ckpt_dir, "last")
        if os.path.exists(cfg.out) and not os.path.isdir(cfg.out):  # else found only once the data has loaded
            raise NotADirectoryError(f"{cfg.out} is a file; --out names the run folder (created if missing)")
        if ckpt.checkpoint_exists(last) and not resume:
            raise FileExistsError(f"{cfg.out} already holds a training run; pass --resume to continue it or "
                                  "choose a new --out")
        if resume and not ckpt.checkpoint_exists(last):
            raise FileNotFoundError(f"nothing to resume: {last} holds no checkpoint")
        # a run stopped before its first last checkpoint (saved on the clock) leaves a log and maybe a
        # best checkpoint: a fresh start would append to the one and overwrite the other. A log of failed
        # starts only (an error before the first step, say a bad option) holds nothing to lose.
        if not resume and (ckpt.checkpoint_exists(os.path.join(self.ckpt_dir, "best"))
                           or _logged_events(self.log_path) - {"start"}):
            raise FileExistsError(f"{cfg.out} holds a training log but no checkpoint to resume from (the run "
                                  "stopped before its first one); delete the folder or choose a new --out")
        if not resume and self.is_main:
            _end_torn_line(self.log_path)  # a killed start's half line would swallow this run's first record
        state = ckpt.load_checkpoint(last) if resume else None
        if state is not None:
            self._check_protocol(state["train_config"])

        self.train_data = PackedClouds.from_list(cfg.data_dir, cfg.train_list, self.device, cfg.patch_size)
        self.val, val_names, val_list = self._validation_set()
        self.sampler = EpochSampler(self.train_data.num_points, cfg.centers_per_epoch, cfg.batch_size, cfg.seed,
                                    self.rank, self.world_size, self.device)

        torch.manual_seed(cfg.seed)  # identical initial weights on every rank
        self.model = MSECNet.from_config(cfg.model_config()).to(self.device)
        if self.distributed and cfg.sync_bn:
            self.model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.model)
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay,
                                           fused=self.device.type == "cuda")
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=cfg.epochs, eta_min=cfg.lr_min)
        self.step = 0
        self.history = {"train_loss": None, "val_loss": None, "val_rmse_deg": None, "best_val_loss": None,
                        "best_epoch": None}
        self.epoch_loss = torch.zeros(2, dtype=torch.float64, device=self.device)  # (sum, steps) this epoch
        self.elapsed_before = 0.0
        self.commit = ckpt.git_commit() if self.is_main else None
        # points_normalised: the clouds reach float32 centred and scaled in float64 (not so before 2026-12-21)
        self.data_names = {"train_clouds": self.train_data.names, "val_clouds": val_names, "val_list": val_list,
                           "points_normalised": True}
        torch.manual_seed(cfg.seed * 7919 + self.rank + 1)  # per-rank dropout streams
        if state is not None:
            self._load_state(state)
            if self.is_main:
                self._cut_log_after(state["step"])
        self.ddp = (torch.nn.parallel.DistributedDataParallel(
            self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None,
            gradient_as_bucket_view=True)
            if self.distributed else self.model)
        # Inductor fuses the BatchNorms (a third of an eager step on the H100) with their neighbours;
        # validation runs the plain module, so eval mode never triggers a second compilation.
        compiled = cfg.compile if cfg.compile is not None else (self.device.type == "cuda" and cfg.backend == "native")
        self.train_forward = torch.compile(self.ddp) if compiled else self.ddp
        self.resumed = state is not None

    def _train_step(self, xyz, gt):
        try:
            return train_step(self.train_forward, self.optimizer, xyz, gt, self.autocast)
        except torch._dynamo.exc.TorchDynamoException as exc:
            # Compiling needs a working inductor toolchain; when compiling was only the default, a
            # machine without one trains eagerly instead of failing (--compile makes it an error).
            if self.config.compile is not None or self.train_forward is self.ddp:
                raise
            error = f"{type(exc).__name__}: {exc}"[:500]
            self.log({"event": "compile_failed", "step": self.step, "error": error})
            if self.is_main:
                print(f"msecnet train: torch.compile failed ({error}); training eagerly (--no-compile skips "
                      "compiling, --compile makes this an error)", file=sys.stderr)
            self.train_forward = self.ddp
            return train_step(self.ddp, self.optimizer, xyz, gt, self.autocast)

    # ------------------------------------------------------------------------------------- setup
    def _setup_device(self):
        cfg = self.config
        if self.distributed:
            local_rank = int(os.environ.get("LOCAL_RANK", self.rank))
            use_cuda = (cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")).startswith("cuda")
            if use_cuda:
                torch.cuda.set_device(local_rank)
            if not dist.is_initialized():
                dist.init_process_group("nccl" if use_cuda else "gloo")
            return torch.device("cuda", local_rank) if use_cuda else torch.device("cpu")
        device = torch.device(cfg.device or ("cuda" if torch.cuda.is_available() else "cpu"))
        if device.type == "cuda":
            if not torch.cuda.is_available():
                raise RuntimeError("--device cuda was asked for but this torch sees no GPU; pass --device cpu")
            if device.index is None:  # "cuda" means the current GPU; set_device needs an index
                device = torch.device("cuda", torch.cuda.current_device())
            torch.cuda.set_device(device)
        return device

    def _validation_set(self):
        cfg = self.config
        name = cfg.val_list
        if name is None:  # automatic: the data's validation list when it has one
            name = VAL_LIST if VAL_LIST in pcpnet.available_lists(cfg.data_dir) else ""
        if not name:
            if self.is_main:
                print("msecnet train: no validation list; training without validation (best = last)", file=sys.stderr)
            return None, [], None
        clouds = PackedClouds.from_list(cfg.data_dir, name, self.device, cfg.patch_size)
        check_held_out(cfg.data_dir, self.train_data.names, clouds.names)
        val = ValidationSet(clouds, cfg.val_patches, cfg.batch_size // self.world_size, cfg.patch_size,
                            seed=cfg.seed + 1, rank=self.rank, world_size=self.world_size)
        return val, clouds.names, name

    def _check_protocol(self, saved):
        mine = dataclasses.asdict(self.config)
        changed = [f"{k}: {saved[k]!r} -> {mine[k]!r}" for k in PROTOCOL_KEYS if saved.get(k) != mine[k]]
        if changed:
            raise ValueError("--resume must keep the run's protocol, but these options differ from the "
                             "checkpoint: " + "; ".join(changed))

    # ------------------------------------------------------------------------------------- state
    def _gather(self, obj):
        if not self.distributed:
            return [obj]
        out = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def state_dict(self):
        """The complete training state (collective under DDP: every rank must call it)."""
        rng = self._gather(ckpt.capture_rng_state())
        return {
            "train_config": dataclasses.asdict(self.config), "model_config": self.config.model_config().to_dict(),
            "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(), "sampler": self.sampler.state_dict(),
            "rng": rng, "epoch": self.sampler.epoch, "step": self.step, "history": dict(self.history),
            "epoch_loss": self.epoch_loss.cpu(), "elapsed_s": self.elapsed_before + self._elapsed(),
            "world_size": self.world_size, "commit": self.commit, "data": self.data_names,
        }

    def _load_state(self, state):
        # the sampler checks only the number of points, and PCPNet-layout clouds all have 100 000
        for key, which in (("train_clouds", "training"), ("val_clouds", "validation")):
            saved, mine = state["data"][key], self.data_names[key]
            if saved != mine:
                gone, new = sorted(set(saved) - set(mine))[:3], sorted(set(mine) - set(saved))[:3]
                raise ValueError(f"the checkpoint's {which} clouds differ from those this run's list names ("
                                 + (f"only in the checkpoint: {gone}; only here: {new}" if gone or new
                                    else "the same clouds in another order") + "); resume with the run's data")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.sampler.load_state_dict(state["sampler"])
        self.step = state["step"]
        self.history = dict(state["history"])
        self.epoch_loss = state["epoch_loss"].to(self.device)
        self.elapsed_before = state["elapsed_s"]
        if state["world_size"] != self.world_size and self.is_main:
            print(f"msecnet train: the run was saved with {state['world_size']} processes and resumes with "
                  f"{self.world_size}: same protocol, but not bit-identical to an uninterrupted run", file=sys.stderr)
        if not state["data"].get("points_normalised") and self.is_main:
            print("msecnet train: the run was saved by an older msecnet, which gave the network the clouds' "
                  "raw float32 coordinates; it resumes on clouds centred and scaled in float64 first: same "
                  "protocol, but not bit-identical to an uninterrupted run", file=sys.stderr)
        rng = state["rng"]
        ckpt.restore_rng_state(rng[self.rank] if self.rank < len(rng) else rng[0])

    def save(self, which):
        """`last` holds the complete state for resuming; `best` only what export needs (the weights and
        the run's records), a third of the size, which matters when checkpoints travel."""
        # a finite loss does not prove finite weights (an overflowing step): never save lost weights
        if not bool(torch.stack([torch.isfinite(p).all() for p in self.model.parameters()]).all()):
            self.log({"event": "stop", "reason": "non_finite_weights", "step": self.step, "epoch": self.sampler.epoch})
            raise FloatingPointError(f"the weights hold NaN or Inf at step {self.step}: the run diverged; nothing "
                                     f"after the last checkpoint in {self.ckpt_dir} was saved")
        state = self.state_dict()
        if not self.is_main:
            return
        if which == "best":
            state = {k: v for k, v in state.items() if k not in RESUME_ONLY_KEYS}
        start = time.perf_counter()
        index = ckpt.save_checkpoint(os.path.join(self.ckpt_dir, which), state, self.config.shard_bytes,
                                     meta={"train_config": state["train_config"]})
        self.log({"event": "checkpoint", "which": which, "step": self.step, "epoch": self.sampler.epoch,
                  "shards": len(index["shards"]), "bytes": index["total_bytes"],
                  "seconds": round(time.perf_counter() - start, 3)})

    # ----------------------------------------------------------------------------------- logging
    def log(self, record):
        if not self.is_main:
            return
        record = dict(record, time=round(time.time(), 3))
        with open(self.log_path, "a") as f:
            f.write(json.dumps(record) + "\n")

    def _cut_log_after(self, step):
        """Drop the records of steps after the checkpoint being resumed (a run killed after it had
        logged them): they are trained again, and would otherwise appear twice."""
        lines = _log_lines(self.log_path)
        kept = [line for line, record in lines if record is not None and record.get("step", 0) <= step]
        if len(kept) < len(lines):
            tmp = self.log_path + ".tmp"
            with open(tmp, "w") as f:
                f.writelines(kept)
            os.replace(tmp, self.log_path)
            self.log({"event": "log_cut", "step": step, "dropped_records": len(lines) - len(kept)})

    def _elapsed(self):
        return time.perf_counter() - self._started

    def _all_mean(self, tensor):
        if self.distributed:
            tensor = tensor.clone()
            dist.all_reduce(tensor)
            tensor /= self.world_size
        return tensor

    def _decide(self, *flags):
        """Flags (checkpoint due, out of time, interrupted) made one for all ranks, so that every rank
        takes the same branch: set where any rank set it (a signal may reach one rank only)."""
        if not self.distributed:
            return flags
        shared = torch.tensor(flags, dtype=torch.int32, device=self.device)
        dist.all_reduce(shared, op=dist.ReduceOp.MAX)
        return tuple(bool(f) for f in shared.tolist())

    # ------------------------------------------------------------------------------------- loop
    def validate(self):
        if self.val is None:
            return {}
        module = self.model
        if self.distributed:  # evaluate exactly the weights and statistics that rank 0 saves
            for buffer in module.buffers():
                dist.broadcast(buffer, 0)
        module.eval()
        sums = self.val.evaluate(module, normal_loss, self.autocast)
        module.train()
        if self.distributed:
            dist.all_reduce(sums)
        return self.val.summarise(sums.cpu())

    def _end_epoch(self):
        """Called once the sampler has entered a new epoch: schedule, validation, best checkpoint."""
        epoch = self.sampler.epoch
        self.scheduler.step()
        sums = self.epoch_loss.clone()
        if self.distributed:
            dist.all_reduce(sums)
        train_loss = float(sums[0] / sums[1].clamp_min(1))
        self.epoch_loss.zero_()
        metrics = self.validate()
        self.history.update(train_loss=train_loss, **metrics)
        best = self.history["best_val_loss"]
        # a NaN loss is never best, and one recorded as best (by an older run) is beaten by any number
        improved = bool(metrics) and math.isfinite(metrics["val_loss"]) and (
            best is None or not math.isfinite(best) or metrics["val_loss"] < best)
        if improved:
            self.history.update(best_val_loss=metrics["val_loss"], best_epoch=epoch)
        self.log({"event": "epoch", "epoch": epoch, "step": self.step, "train_loss": train_loss,
                  "val_loss": metrics.get("val_loss"), "val_rmse_deg": metrics.get("val_rmse_deg"),
                  "lr": self.optimizer.param_groups[0]["lr"], "best": improved})
        if self.is_main and self.config.show_progress is not False:
            val = (f", val loss {metrics['val_loss']:.4f}, val centre RMSE {metrics['val_rmse_deg']:.2f} deg"
                   if metrics else "")
            progress_write(f"epoch {epoch}/{self.config.epochs}: train loss {train_loss:.4f}{val}"
                           f"{' (best)' if improved else ''}, {self._elapsed() / 60:.1f} min")
        if improved:
            self.save("best")

    def run(self):
        cfg = self.config
        self._started = time.perf_counter()
        if self.is_main:
            os.makedirs(self.run_dir, exist_ok=True)
        total = cfg.epochs * self.sampler.steps_per_epoch
        target = min(total, cfg.max_steps) if cfg.max_steps is not None else total
        self.log({"event": "start", "step": self.step, "epoch": self.sampler.epoch, "resumed": self.resumed,
                  "target_step": target, "total_steps": total, "world_size": self.world_size,
                  "device": str(self.device), "backend": cfg.backend, "commit": self.commit,
                  "config": dataclasses.asdict(cfg), "train_clouds": len(self.train_data.names),
                  "train_points": self.train_data.num_points})
        disable = True if not self.is_main else (None if cfg.show_progress is None else not cfg.show_progress)
        bar = progress(total=max(target - self.step, 0), desc="train", unit="step", disable=disable)
        last_ckpt = time.perf_counter()
        window_start, window_steps = time.perf_counter(), 0
        running = torch.zeros((), dtype=torch.float64, device=self.device)
        reason = "done"
        saved_now = False
        with bar, _stop_signals() as signalled:  # through the final save: a signal during it waits for it
            while self.step < target:
                # the step's epoch and learning rate, before an epoch's end moves both on
                epoch, lr = self.sampler.epoch, self.optimizer.param_groups[0]["lr"]
                xyz, gt, _ = self.train_data.patches(self.sampler.next(), cfg.patch_size)
                loss = self._train_step(xyz, gt)
                self.step += 1
                running += loss
                self.epoch_loss += torch.stack([loss.double(), torch.ones((), dtype=torch.float64, device=self.device)])
                window_steps += 1
                bar.update(1)
                saved_now = False
                if self.sampler.position == 0:
                    # validation (and a best checkpoint); "last" is saved on the clock below, not every
                    # epoch: at 0.2 s a save, every epoch would add 30 s to a 30-minute run
                    paused = time.perf_counter()
                    self._end_epoch()
                    window_start += time.perf_counter() - paused  # patches/s counts training steps only
                logged = self.step % cfg.log_every == 0 or self.step == target
                if logged:
                    mean = float(self._all_mean(running / window_steps))
                    seconds = time.perf_counter() - window_start
                    record = {"event": "train", "step": self.step, "epoch": epoch, "loss": mean, "lr": lr,
                              "patches_per_s": round(window_steps * cfg.batch_size / max(seconds, 1e-9), 1),
                              "gpu_mem_mb": _memory_mb(self.device), "elapsed_s": round(self._elapsed(), 1)}
                    self.log(record)
                    bar.set_postfix(loss=f"{mean:.4f}", epoch=epoch)
                    running.zero_()
                    window_start, window_steps = time.perf_counter(), 0
                    self._stop_if_not_finite(mean, epoch)
                # the clock, and a stop asked for by a signal: checked every step by one process (host
                # values only), at log steps under DDP, where the ranks must agree
                if logged or not self.distributed:
                    now = time.perf_counter()
                    due, out_of_time, interrupted = self._decide(
                        now - last_ckpt >= cfg.checkpoint_minutes * 60,
                        cfg.time_limit is not None and self._elapsed() >= cfg.time_limit * 60, bool(signalled))
                    if interrupted or out_of_time:
                        reason = "interrupted" if interrupted else "time_limit"
                        if interrupted and self.is_main:
                            progress_write("msecnet train: stopping on a signal after step "
                                           f"{self.step}; --resume continues from its checkpoint")
                        break
                    if due:
                        self._stop_if_not_finite(float(running), epoch)  # never a checkpoint of lost weights
                        self.save("last")
                        last_ckpt, saved_now = time.perf_counter(), True
                        window_start += last_ckpt - now
            if self.step >= total:
                reason = "done"
            elif self.step >= target:
                reason = "max_steps"
            if not saved_now:
                if not self.distributed:  # under DDP the last log step checked (a stop comes at one)
                    self._stop_if_not_finite(float(running), self.sampler.epoch)
                self.save("last")
        summary = {"event": "stop", "reason": reason, "step": self.step, "epoch": self.sampler.epoch,
                   "total_steps": total, "elapsed_s": round(self._elapsed(), 1), **self.history}
        self.log(summary)
        return summary

    def _stop_if_not_finite(self, loss, epoch):
        """A NaN or infinite loss means the weights are lost: stop, and leave the last checkpoint as it is."""
        if math.isfinite(loss):
            return
        self.log({"event": "stop", "reason": "non_finite_loss", "step": self.step, "epoch": epoch})
        raise FloatingPointError(f"the training loss is {loss} at step {self.step}: the run diverged or a cloud "
                                 f"holds bad values; nothing after the last checkpoint in {self.ckpt_dir} was saved")


@contextlib.contextmanager
def _stop_signals():
    """SIGINT (Ctrl-C) and SIGTERM ask the loop to stop after the current step and save a last
    checkpoint, instead of killing it with nothing saved; a second one acts as usual. Yields the list
    of signals received. Handlers are installed from the main thread only, and not over a signal the
    process ignores (a background job's SIGINT)."""
    received = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    previous = {s: h for s, h in previous.items() if h is not signal.SIG_IGN}

    def restore():
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)

    def ask_to_stop(signum, frame):  # no printing here: the loop says so when it stops
        received.append(signum)
        restore()

    for s in previous:
        signal.signal(s, ask_to_stop)
    try:
        yield received
    finally:
        restore()


def _log_lines(path):
    """(line, record) for each line of a training log (none when there is no log); record is None for
    a line that does not parse, such as the torn last line of a killed run or a blank one."""
    if not os.path.exists(path):
        return []
    with open(path) as f:
        lines = f.readlines()
    out = []
    for line in lines:
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            record = None
        out.append((line, record if isinstance(record, dict) else None))
    return out


def _end_torn_line(path):
    """Ends the log's last line where a killed write left it without its newline."""
    if not os.path.isfile(path) or os.path.getsize(path) == 0:
        return
    with open(path, "rb+") as f:
        f.seek(-1, os.SEEK_END)
        if f.read(1) != b"\n":
            f.write(b"\n")


def _logged_events(path):
    """The events a training log holds (empty when there is none)."""
    return {record.get("event") for _, record in _log_lines(path) if record is not None}


def train(config, resume=False):
    """Train (or resume) a run; returns the final summary record."""
    trainer = Trainer(config, resume=resume)
    summary = trainer.run()
    if trainer.distributed:
        dist.destroy_process_group()
    return summary
