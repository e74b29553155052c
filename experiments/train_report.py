"""What ``experiments.train`` prints: the first line, status lines, the final table, and
for the demo its comparison with the data and a learning-curve PNG."""

from __future__ import annotations

import math
import sys
from pathlib import Path

from mimoq_jax.config import method_summary
from mimoq_jax.errors import UserError
from mimoq_jax.stats import royston_coefficient
from mimoq_jax.training import Reporter, Status

# The same name as experiments.plot's figure, so a later plot of the folder replaces it.
LEARNING_CURVES = "learning_curves.png"


def duration(seconds: float) -> str:
    """``"42 s"``, ``"12.5 min"``, ``"27.1 h"``, ``"3.2 days"``."""
    if not math.isfinite(seconds):
        return "?"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h" if seconds < 172800 else f"{seconds / 86400:.1f} days"


def status_line(s: Status, first_rate: bool = False) -> str:
    """One status line. Before a chunk has been timed (the one that compiles) the speed
    reads ``measuring`` and there is no eta; ``first_rate``: add the whole run's
    projected time (on the first line that has a rate)."""
    mean, std, n = s.score
    score = "-" if n == 0 else f"{mean:.1f} ± {std:.1f}"
    speed = ("measuring upd/s" if s.updates_per_s is None
             else f"{s.updates_per_s:,.0f} upd/s")
    # A figure the agent does not compute (None: BC's critic, a temperature) is left out.
    parts = [f"step {s.step}/{s.steps}", f"{speed} x {s.rows}"]
    if s.critic_loss is not None:
        parts.append(f"critic {s.critic_loss:.3g}")
    if s.q_mean is not None:
        parts.append(f"Q {s.q_mean:.3g}" + ("" if s.q_start is None
                                            else f" (start {s.q_start:.3g})"))
    if s.q_spread is not None:
        parts.append(f"spread {s.q_spread:.3g}"
                     + ("" if s.q_pi_spread is None else f" (pi {s.q_pi_spread:.3g})"))
    if s.alpha is not None:
        parts.append(f"alpha {s.alpha:.3g}")
    if s.pessimism_ratio is not None:
        parts.append(f"pessimism/r {s.pessimism_ratio:.2g}")
    if s.policy_std is not None:
        parts.append(f"pi std {s.policy_std:.2g}"
                     + ("" if s.entropy is None else f" H {s.entropy:.2g}"))
    line = " | ".join(parts + [f"score {score}"])
    if s.eta_seconds is not None and s.step < s.steps:
        line += f" | eta {duration(s.eta_seconds)}"
    if s.diverged:
        line += f" | diverged {s.diverged}/{s.rows}"
    if s.q_out_of_bounds:
        line += f" | Q OUT OF BOUNDS {s.q_out_of_bounds}/{s.rows}"
    if first_rate and s.eta_seconds is not None and s.step < s.steps:
        line += f" (all {s.steps:,} steps at this rate: {duration(s.eta_seconds)} more)"
    return line


def interrupted_message(error: KeyboardInterrupt, folder: Path | None) -> str:
    """What a stop left behind, read from the run folder itself (``folder``: the run
    that was going on, None before its folder is known)."""
    from mimoq_jax.checkpoint import CheckpointManager
    from mimoq_jax.records import CHECKPOINT_DIR
    steps = CheckpointManager(folder / CHECKPOINT_DIR).steps() if folder else []
    at = f" at step {error.step}" if hasattr(error, "step") else ""
    if not steps:
        return (f"interrupted{at}: no checkpoint yet (stopped during start-up); re-run the "
                "same command to start again")
    return (f"interrupted{at}: newest checkpoint at step {steps[0]} in {folder}; re-run the "
            "same command to resume from it")


def _err(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


class TensorBoardWriter:
    """Every numeric field of the loop's records as TensorBoard scalars under
    ``<folder>/tensorboard``, tagged ``<kind>/<field>`` per agent (``<run>/seed<i>``); a
    vector (e.g. per-head Q) as one scalar per element. Needs ``tensorboardX``."""

    SKIP = ("step", "row", "seed_index", "diverged_step")

    def __init__(self, folder: Path):
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            raise UserError("--tensorboard needs the tensorboardX package "
                            "(pip install tensorboardX)") from None
        self.folder, self.make, self.writers = folder / "tensorboard", SummaryWriter, {}

    def write(self, kind: str, recs: list[dict]) -> None:
        for r in recs:
            agent = f"{r['run']}/seed{r['seed_index']}"
            if agent not in self.writers:
                self.writers[agent] = self.make(str(self.folder / agent))
            w = self.writers[agent]
            for key, value in r.items():
                if key in self.SKIP or isinstance(value, (str, dict, bool)) or value is None:
                    continue
                values = value if isinstance(value, list) else [value]
                for i, v in enumerate(values):
                    if isinstance(v, (int, float)) and math.isfinite(v):
                        tag = f"{kind}/{key}" + (f"/{i}" if isinstance(value, list) else "")
                        w.add_scalar(tag, v, r["step"])
            w.flush()

    def close(self) -> None:
        for w in self.writers.values():
            w.close()
        self.writers = {}


class PrintReporter(Reporter):
    """Status lines on stdout, everything else on stderr; records to TensorBoard too
    when ``tensorboard`` is set (per run folder, see ``describe``)."""

    def __init__(self, demo: bool, paper_command: str, tensorboard: bool = False):
        self.demo, self.paper_command = demo, paper_command
        self.first_status = True
        self.tensorboard, self.writer = tensorboard, None
        if tensorboard:
            TensorBoardWriter(Path("."))  # refuse a missing package before any work

    def start(self, opts) -> None:
        if self.demo:
            print(f"demo: {opts.steps:,} steps of a demo-sized agent on the shipped "
                  f"hopper-medium-replay sample (a few minutes on a CPU); the paper's "
                  f"protocol is e.g. `{self.paper_command}`", flush=True)

    def describe(self, cfg, grid, opts, dataset, out: Path) -> None:
        if self.tensorboard:
            if self.writer is not None:
                self.writer.close()
            self.writer = TensorBoardWriter(out)
        rows = len(grid) * opts.seeds
        _err(f"{dataset.spec.name}: {dataset.data['rewards'].shape[0]} transitions from "
             f"{dataset.description}; {rows} agent(s) ({len(grid)} sweep point(s) x "
             f"{opts.seeds} seed(s)); {method_summary(cfg)}; min of K heads ~ "
             f"mean - {royston_coefficient(cfg.num_members):.2f} std (Royston); "
             f"evaluated in {dataset.eval_env.gym_id}; run folder {out}")

    def message(self, text: str) -> None:
        _err(text)

    def records(self, kind: str, recs: list[dict]) -> None:
        if self.writer is not None:
            self.writer.write(kind, recs)

    def status(self, s: Status) -> None:
        print(status_line(s, first_rate=self.first_status), flush=True)
        if s.updates_per_s is not None:
            self.first_status = False

    def final(self, summary: dict, dataset, out: Path) -> None:
        if self.writer is not None:
            self.writer.close()
        print(f"\nfinal normalised scores, {dataset.spec.name}, step {summary['step']}")
        print(f"{'run':<32} {'score (mean ± std)':>20}  per seed")
        for r in summary["runs"]:
            seeds = " ".join("div" if i in r["diverged_seeds"] else f"{s:.1f}"
                             for i, s in enumerate(r["scores"]))
            print(f"{r['run']:<32} {r['score_mean']:>11.1f} ± {r['score_std']:<6.1f}  {seeds}")
            if r["diverged_seeds"]:
                print(f"  diverged seeds: {r['diverged_seeds']} at steps {r['diverged_steps']}")
        if self.demo:
            self._demo_comparison(summary, dataset, out)

    def _demo_comparison(self, summary: dict, dataset, out: Path) -> None:
        data_score, policy_score = demo_reference_scores(dataset)
        ours = summary["runs"][0]["score_mean"]
        print(f"demo score {ours:.1f}: the demo data's own episodes score {data_score:.1f}, "
              f"the policy that collected it {policy_score:.1f} (normalised)")
        from experiments import plot
        try:
            png = out / LEARNING_CURVES
            plot.plot_learning_curves(plot.load_runs([str(out)]), png, references={
                "the demo data's episodes": data_score, "its behaviour policy": policy_score})
            print(f"wrote {png}")
        except UserError as e:
            _err(f"warning: no learning curve: {e}")


class FollowerReporter(PrintReporter):
    """Process ``index`` > 0 of a multi-process run: its own notices and warnings, each
    line naming the process, and its agents' TensorBoard scalars (one folder per agent,
    so processes never share a file); process 0 prints the run's description, status
    lines and final table."""

    def __init__(self, index: int, tensorboard: bool = False):
        super().__init__(demo=False, paper_command="", tensorboard=tensorboard)
        self.prefix = f"process {index}: "

    def start(self, opts) -> None:
        pass

    def describe(self, cfg, grid, opts, dataset, out: Path) -> None:
        if self.tensorboard:
            if self.writer is not None:
                self.writer.close()
            self.writer = TensorBoardWriter(out)

    def message(self, text: str) -> None:
        _err(self.prefix + text)

    def status(self, s: Status) -> None:
        pass

    def final(self, summary: dict, dataset, out: Path) -> None:
        if self.writer is not None:
            self.writer.close()


def demo_reference_scores(dataset) -> tuple[float, float]:
    """(normalised return of the demo data's episodes, of its behaviour policy), from the
    file's attributes (NaN when absent)."""
    import h5py
    path = dataset.identity.get("path")
    try:
        with h5py.File(path, "r") as f:
            return (float(f.attrs.get("dataset_normalized_score", math.nan)),
                    float(f.attrs.get("normalized_score", math.nan)))
    except (OSError, TypeError):
        return math.nan, math.nan
