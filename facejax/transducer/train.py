"""Training: Adam with a learning-rate schedule, early stopping on a validation split.

The loss is the mean squared error of the controls in units of their range,
``((u_pred − u) / (hi − lo))²`` averaged over controls and samples, so the jaw (0–0.5 rad)
counts as much as a muscle (0–1). One epoch is one jitted ``lax.scan`` over shuffled
mini-batches (the last partial batch is dropped); the weights of the best validation epoch are
kept, and training stops after ``patience`` epochs without improvement. Everything is seeded:
the same data and settings give bit-identical weights on the same machine.
"""

from __future__ import annotations

import dataclasses
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from facejax.atomic import atomic_path
from facejax.errors import FacejaxError
from facejax.fit.observe import fit_bounds
from facejax.plotting import pyplot
from facejax.transducer.data import observer_identity
from facejax.transducer.features import batch_inputs, neutral_jit
from facejax.transducer.model import MLP, Transducer, make_transducer

SCHEDULES = ("constant", "cosine", "exponential", "warmup_cosine")
FINAL_LR_FRACTION = 0.01  # cosine / exponential decay to this share of the peak rate
INIT_LAST_SCALE = 0.1  # the output layer starts with its weights scaled by this


@dataclasses.dataclass(frozen=True)
class TrainSettings:
    """The ``[transducer]`` training keys (see :class:`facejax.config.TransducerConfig`)."""

    hidden: tuple[int, ...] = (256, 256)
    activation: str = "gelu"
    learning_rate: float = 1e-3
    schedule: str = "cosine"
    weight_decay: float = 0.0
    epochs: int = 200
    batch_size: int = 256
    patience: int = 20
    validation_fraction: float = 0.1
    seed: int = 0

    def __post_init__(self):
        if self.schedule not in SCHEDULES:
            raise FacejaxError(f"transducer.schedule: expected one of {', '.join(SCHEDULES)}, "
                               f"got {self.schedule!r}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))

    @staticmethod
    def from_config(t, **changes) -> TrainSettings:
        names = {f.name for f in dataclasses.fields(TrainSettings)}
        return dataclasses.replace(TrainSettings(**{k: getattr(t, k) for k in names}), **changes)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d


@dataclasses.dataclass
class TrainResult:
    """The best network and the run: ``history`` has one entry per epoch (epoch 0 is the
    untrained network) of train_loss, val_loss and lr."""

    mlp: MLP
    x_mean: np.ndarray
    x_std: np.ndarray
    history: dict
    best_epoch: int
    initial_val_loss: float
    best_val_loss: float
    stopped_early: bool
    steps: int
    seconds: float
    train_index: np.ndarray
    val_index: np.ndarray


def schedule(s: TrainSettings, total_steps: int):
    """The learning rate per step (an optax schedule)."""
    lr, total = s.learning_rate, max(1, total_steps)
    if s.schedule == "constant":
        return optax.constant_schedule(lr)
    if s.schedule == "cosine":
        return optax.cosine_decay_schedule(lr, total, alpha=FINAL_LR_FRACTION)
    if s.schedule == "exponential":
        return optax.exponential_decay(lr, total, FINAL_LR_FRACTION)
    return optax.warmup_cosine_decay_schedule(0.0, lr, max(1, total // 20), total,
                                              end_value=FINAL_LR_FRACTION * lr)


def optimizer(s: TrainSettings, total_steps: int) -> optax.GradientTransformation:
    lr = schedule(s, total_steps)
    opt = optax.adamw(lr, weight_decay=s.weight_decay) if s.weight_decay > 0 else optax.adam(lr)
    return optax.chain(optax.clip_by_global_norm(1.0), opt)


def split(n: int, fraction: float, seed: int, groups: np.ndarray | None = None
          ) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) row indices of ``n`` samples: a seeded permutation of the groups
    (rows sharing a ``groups`` value stay on one side; default one group per row), at least
    one group each side."""
    groups = np.arange(n) if groups is None else np.asarray(groups)
    uniq = np.unique(groups)
    if len(uniq) < 2:
        raise FacejaxError(f"transducer: expected at least 2 valid samples to train, got "
                           f"{len(uniq)}")
    perm = np.random.default_rng([seed, 7]).permutation(len(uniq))
    nval = min(len(uniq) - 1, max(1, int(round(fraction * len(uniq)))))
    val = np.isin(groups, uniq[perm[:nval]])
    return np.flatnonzero(~val), np.flatnonzero(val)


def standardisation(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) per input column; constant columns get std 1."""
    mean = x.mean(0)
    std = x.std(0)
    return mean, np.where(std > 1e-8 * max(float(std.max()), 1e-30), std, 1.0)


def _loss(mlp: MLP, x, y):
    p = jax.nn.sigmoid(jax.vmap(mlp)(x))
    return jnp.mean((p - y) ** 2)


def fit_mlp(x: np.ndarray, y01: np.ndarray, s: TrainSettings = TrainSettings(),
            progress=None, description: str = "training", dtype=jnp.float32,
            groups: np.ndarray | None = None) -> TrainResult:
    """Train an MLP from raw inputs ``x`` (N, nin) to targets ``y01`` (N, nout) in [0, 1]
    (controls scaled to their range); ``groups`` (N,) keeps related rows on one side of the
    validation split; ``progress`` a rich Progress (or None)."""
    t0 = time.perf_counter()
    x = np.asarray(x, np.float64)
    y01 = np.asarray(y01, np.float64)
    if x.ndim != 2 or y01.ndim != 2 or len(x) != len(y01):
        raise FacejaxError(f"transducer: inputs {x.shape} and targets {y01.shape} do not match")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y01))):
        raise FacejaxError("transducer: non-finite inputs or targets")
    tr_i, va_i = split(len(x), s.validation_fraction, s.seed, groups)
    mean, std = standardisation(x[tr_i])
    xs = jnp.asarray((x - mean) / std, dtype)
    ys = jnp.asarray(y01, dtype)
    xt, yt, xv, yv = xs[tr_i], ys[tr_i], xs[va_i], ys[va_i]
    ntrain = len(tr_i)
    B = min(s.batch_size, ntrain)
    nstep = ntrain // B
    opt = optimizer(s, s.epochs * nstep)
    key = jax.random.PRNGKey(s.seed)
    mlp = MLP(x.shape[1], s.hidden, y01.shape[1], s.activation, jax.random.fold_in(key, 0),
              dtype)
    # Start at the mean target: the last layer's bias at its logit, its weights small.
    ybar = np.clip(y01[tr_i].mean(0), 0.02, 0.98)
    last = mlp.layers[-1]
    mlp = eqx.tree_at(lambda m: (m.layers[-1].weight, m.layers[-1].bias), mlp,
                      (INIT_LAST_SCALE * last.weight,
                       jnp.asarray(np.log(ybar) - np.log1p(-ybar), dtype)))
    params, static = eqx.partition(mlp, eqx.is_inexact_array)
    state = opt.init(params)

    @eqx.filter_jit
    def epoch(params, state, k, xt, yt):
        perm = jax.random.permutation(k, ntrain)[: nstep * B].reshape(nstep, B)

        def step(carry, idx):
            p, st = carry
            loss, g = eqx.filter_value_and_grad(
                lambda q: _loss(eqx.combine(q, static), xt[idx], yt[idx]))(p)
            upd, st = opt.update(g, st, p)
            return (eqx.apply_updates(p, upd), st), loss

        (params, state), losses = jax.lax.scan(step, (params, state), perm)
        return params, state, jnp.mean(losses)

    @eqx.filter_jit
    def evaluate(params, xa, ya):
        return _loss(eqx.combine(params, static), xa, ya)

    lr_of = schedule(s, s.epochs * nstep)
    v0 = float(evaluate(params, xv, yv))
    hist = {"epoch": [0], "train_loss": [float(evaluate(params, xt, yt))], "val_loss": [v0],
            "lr": [float(lr_of(0))]}
    best, best_params, best_epoch, stale = v0, params, 0, 0
    task = progress.add_task(f"{description}: {s.epochs} epochs", total=s.epochs) \
        if progress is not None else None
    stopped = False
    for e in range(1, s.epochs + 1):
        params, state, tl = epoch(params, state, jax.random.fold_in(key, e), xt, yt)
        vl = float(evaluate(params, xv, yv))
        hist["epoch"].append(e)
        hist["train_loss"].append(float(tl))
        hist["val_loss"].append(vl)
        hist["lr"].append(float(lr_of(e * nstep)))
        if not math.isfinite(vl):
            raise FacejaxError(f"transducer: training diverged at epoch {e} (validation loss "
                               f"{vl}); lower transducer.learning_rate")
        if vl < best:
            best, best_params, best_epoch, stale = vl, params, e, 0
        else:
            stale += 1
        if task is not None:
            progress.update(task, advance=1, description=f"{description}: val {vl:.2e} "
                                                         f"(best {best:.2e} @ {best_epoch})")
        if stale >= s.patience:
            stopped = True
            break
    if task is not None:
        progress.update(task, completed=s.epochs)
    return TrainResult(mlp=eqx.combine(best_params, static), x_mean=mean, x_std=std,
                       history=hist, best_epoch=best_epoch, initial_val_loss=v0,
                       best_val_loss=best, stopped_early=stopped, steps=len(hist["epoch"]) - 1,
                       seconds=time.perf_counter() - t0, train_index=tr_i, val_index=va_i)


def dataset_inputs(obs, ds, batch: int = 512, ref=None, clean: bool = False) -> np.ndarray:
    """(N, nin) network inputs of a dataset's features (``clean``: without the noise)."""
    dtype = np.asarray(obs.basis.origin).dtype
    ref = neutral_jit(obs) if ref is None else ref
    uv = ds.uv_clean if clean else ds.uv
    out = []
    for k in range(0, len(ds), batch):
        a, p = uv[k:k + batch], ds.pose[k:k + batch]
        m = len(a)
        if m < batch and len(ds) > batch:  # keep one compiled shape
            a = np.concatenate([a, np.repeat(a[-1:], batch - m, 0)])
            p = np.concatenate([p, np.repeat(p[-1:], batch - m, 0)])
        out.append(np.asarray(batch_inputs(obs, ref, jnp.asarray(a, dtype),
                                           jnp.asarray(p, dtype)))[:m])
    return np.concatenate(out).astype(np.float64)


def scaled_targets(u: np.ndarray) -> np.ndarray:
    """Controls (N, NFIT) → [0, 1] per control range."""
    lo, hi = fit_bounds()
    return (np.asarray(u, np.float64) - lo) / (hi - lo)


def train_transducer(obs, ds, s: TrainSettings = TrainSettings(), progress=None
                     ) -> tuple[Transducer, TrainResult]:
    """Train on dataset ``ds`` observed through ``obs``: inputs from its noisy features, targets
    its controls; samples with non-finite features are dropped."""
    ident = observer_identity(obs)
    meta_v = ds.meta.get("observer", {}).get("vertices")
    if meta_v is not None and list(meta_v) != ident["vertices"]:
        raise FacejaxError("transducer: the dataset's feature points differ from the observer's")
    keep = ds.valid()
    ds = ds.subset(keep)
    x = dataset_inputs(obs, ds)
    res = fit_mlp(x, scaled_targets(ds.u), s, progress, groups=ds.group)
    tr = make_transducer(res.mlp, res.x_mean, res.x_std, np.asarray(obs.vertices))
    return tr, res


def plot_history(path, res: TrainResult, title: str = "transducer training", dpi: int = 130):
    """Training and validation loss (log scale) and the learning rate per epoch, as a PNG."""
    plt = pyplot()


    h = res.history
    fig, ax = plt.subplots(figsize=(7, 4.2), layout="constrained")
    ax.semilogy(h["epoch"][1:], h["train_loss"][1:], label="train (mean over the epoch)")
    ax.semilogy(h["epoch"], h["val_loss"], label="validation")
    ax.axvline(res.best_epoch, color="0.5", ls=":", lw=1,
               label=f"best epoch {res.best_epoch} ({res.best_val_loss:.2e})")
    ax.axhline(res.initial_val_loss, color="C1", ls="--", lw=0.8, alpha=0.6,
               label=f"untrained ({res.initial_val_loss:.2e})")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE of controls / range")
    ax.grid(alpha=0.3, which="both")
    lr = ax.twinx()
    lr.plot(h["epoch"], h["lr"], color="0.6", lw=0.8)
    lr.set_ylabel("learning rate", color="0.5")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(title, fontsize=10)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, facecolor="white")
    plt.close(fig)
