"""Training speed before/after, side by side in one run (JSON in benchmarks/results/training.json).

"Before" is the previous training forward, kept here verbatim in its autograd form
(:func:`stepwise_forward`: the recurrence stepped with autograd recording every operation,
a 4-D × 2-D product per tap); "after" is ``GGNNPolicy.forward`` (hand-written BPTT per layer,
2-D products). Both train the same trainer state on the same batches, alternating epoch by
epoch, at 1 and 2 torch threads. With ``--pipeline`` it also times one whole
train-with-DAgger pipeline of a config (after only: the before pipeline is the 990 s of
``benchmarks/results/flocking.json`` from an earlier day, or rerun it with ``--pipeline-before``).

    python benchmarks/bench_training.py [--rounds 3] [--pipeline CONFIG] [--pipeline-threads T]
        [--pipeline-before]

With ``--baseline REV`` it instead compares a git revision (a ``git worktree`` of it) with this
tree: epochs on one trainer alternating between REV's training forward and ours (in one process:
the steadiest figure), epochs in separate processes per tree alternating (the whole tree, but
process-to-process spread is large here), then one whole pipeline each; the result goes under
``"revision_ab"`` in the same JSON.

    python benchmarks/bench_training.py --baseline REV [--rounds 3] [--threads 1 2]
        [--pipeline CONFIG --pipeline-threads T]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import types
from collections.abc import Callable
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

import torch
from revisions import revision_tree, short_commit  # this folder: run as a script
from torch import Tensor

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm_runtime.config import load_yaml_config  # noqa: E402 - after the path fix
from swarm_runtime.model.config import FilterForm  # noqa: E402
from swarm_runtime.model.torch_ggnn import GGNNPolicy  # noqa: E402
from swarm_runtime.tasks import get_task  # noqa: E402
from swarm_runtime.train.config import TrainConfig  # noqa: E402
from swarm_runtime.train.dagger import DaggerTrainer  # noqa: E402
from swarm_runtime.train.dataset import generate_expert_dataset  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def _mlp(h: Tensor, layers: Any, final: str) -> Tensor:
    """The MLP as it was: a batched tensor times each matrix, then the bias."""
    n = len(layers) // 2
    for j in range(n):
        h = h @ layers[2 * j] + layers[2 * j + 1]
        if j < n - 1:
            h = torch.relu(h)
        elif final == "tanh":
            h = torch.tanh(h)
    return h


def stepwise_forward(self: GGNNPolicy, features: Tensor, supports: Tensor, form: FilterForm | str) -> Tensor:
    """The training forward before this change (autograd through every step)."""
    delayed = FilterForm(form) is FilterForm.DELAYED
    batch, steps, agents, _ = features.shape
    k = self.config.taps
    encoded = _mlp(features, self._encoder, final="tanh")
    stacked = [self._stacked_filters(i) for i in range(len(self.config.ggnn_features))]
    first_input = torch.einsum(
        "kbtng,kgf->btnf", self._sequence_taps(supports, encoded, delayed), stacked[0][1]
    )
    state = self.initial_state(batch, agents, form)
    xs, previous = list(state.states), list(state.previous_taps)
    last_states = []
    step_supports, step_encoded, step_first_input = (
        supports.unbind(dim=1),
        encoded.unbind(dim=1),
        first_input.unbind(dim=1),
    )
    for t in range(steps):
        support = step_supports[t]
        u = step_encoded[t]
        for layer in range(len(xs)):
            a_all, b_all = stacked[layer]
            x_taps = self._taps(support, xs[layer], previous[2 * layer] if delayed else None)
            if delayed:
                previous[2 * layer] = x_taps[:k]
            from_state = torch.einsum("kbng,kgf->bnf", x_taps, a_all)
            if layer == 0:
                from_input = step_first_input[t]
            else:
                u_taps = self._taps(support, u, previous[2 * layer + 1] if delayed else None)
                if delayed:
                    previous[2 * layer + 1] = u_taps[:k]
                from_input = torch.einsum("kbng,kgf->bnf", u_taps, b_all)
            u = self._update(layer, from_state, from_input)
            xs[layer] = u
        last_states.append(u)
    last = torch.stack(last_states, dim=1)
    y_taps = self._sequence_taps(supports, last, delayed)
    filtered = torch.einsum("kbtng,kgf->btnf", y_taps, self.param("output.Y")) + self.param("output.b_y")
    return self.config.max_output * torch.tanh(_mlp(filtered, self._readout, final="linear"))


def _timed_epochs(
    trainer: DaggerTrainer, variants: dict[str, Callable[[], None]], rounds: int, alternate: bool
) -> dict[str, list[float]]:
    """A warm-up epoch, then ``rounds`` epochs of each variant (``variants[label]()`` switches to
    it); with ``alternate`` every other round runs the variants in reverse order."""
    trainer.train_epoch()  # warm-up (allocator, first calls)
    times: dict[str, list[float]] = {label: [] for label in variants}
    for r in range(rounds):
        labels = list(variants) if not alternate or r % 2 == 0 else list(variants)[::-1]
        for label in labels:
            variants[label]()
            started = time.perf_counter()
            trainer.train_epoch()
            times[label].append(time.perf_counter() - started)
    return times


def epochs_side_by_side(config: TrainConfig, rounds: int, threads: int) -> dict[str, Any]:
    dataset = generate_expert_dataset(get_task(config.task), config.dataset)
    with TemporaryDirectory() as tmp:
        trainer = DaggerTrainer(config.replace(threads=threads), Path(tmp), dataset=dataset, progress=False)
        torch.set_num_threads(threads)
        before = types.MethodType(stepwise_forward, trainer.policy)
        after = trainer.policy.forward

        def use(forward: Callable[..., Tensor]) -> None:
            trainer.policy.forward = forward  # type: ignore[method-assign]

        variants = {"before": lambda: use(before), "after": lambda: use(after)}
        times = _timed_epochs(trainer, variants, rounds, alternate=False)
        medians = {name: statistics.median(v) for name, v in times.items()}
        return {
            "threads": threads,
            "runs_s": times,
            "median_s": medians,
            "speedup": medians["before"] / medians["after"],
        }


# Run in a fresh interpreter with one tree's package on PYTHONPATH, so both trees run the same
# measuring code. argv: config, threads, epochs (0: the whole pipeline instead).
_WORKER = r"""
import json, sys, time
from pathlib import Path
from tempfile import TemporaryDirectory
import torch
from swarm_runtime.config import load_yaml_config
from swarm_runtime.tasks import get_task
from swarm_runtime.train.config import TrainConfig
from swarm_runtime.train.dagger import DaggerTrainer
from swarm_runtime.train.dataset import generate_expert_dataset
config_path, threads, epochs = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
config = load_yaml_config(config_path, TrainConfig).replace(threads=threads)
torch.set_num_threads(threads)
with TemporaryDirectory() as tmp:
    if epochs == 0:
        started = time.perf_counter()
        DaggerTrainer(config, Path(tmp), progress=False).run()
        print(json.dumps({"pipeline_s": time.perf_counter() - started}))
    else:
        config = config.replace(epoch_trajectories=None)
        dataset = generate_expert_dataset(get_task(config.task), config.dataset)
        trainer = DaggerTrainer(config, Path(tmp), dataset=dataset, progress=False)
        trainer.train_epoch()  # warm-up (allocator, first calls)
        times = []
        for _ in range(epochs):
            started = time.perf_counter()
            trainer.train_epoch()
            times.append(time.perf_counter() - started)
        print(json.dumps({"epoch_s": times, "val_loss": trainer.validation_loss()}))
"""


def _in_tree(tree: Path, config: Path, threads: int, epochs: int) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run([sys.executable, "-c", _WORKER, str(config), str(threads), str(epochs)],
                          env=env, capture_output=True, text=True, check=True)  # fmt: skip
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def _swap_forward(base: Path) -> Any:
    """REV's training forward beside this tree's, and a switch between them for one policy.

    Loads REV's ``model/recurrence.py`` and ``model/torch_ggnn.py`` under other names; the switch
    sets the policy's ``forward`` and ``_sequence_filter`` and the recurrence those call. So the
    in-process comparison covers exactly the training forward of the two trees, nothing else.
    """
    import importlib.util

    import swarm_runtime.model.recurrence as recurrence

    def load(name: str, path: Path) -> Any:
        spec = importlib.util.spec_from_file_location(name, path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        return module

    base_recurrence = load("baseline_recurrence", base / "swarm_runtime" / "model" / "recurrence.py")
    base_model = load("baseline_torch_ggnn", base / "swarm_runtime" / "model" / "torch_ggnn.py")
    ours = recurrence.gated_recurrence

    def use(policy: GGNNPolicy, baseline: bool) -> None:
        recurrence.gated_recurrence = base_recurrence.gated_recurrence if baseline else ours  # type: ignore[assignment]
        cls = base_model.GGNNPolicy if baseline else GGNNPolicy
        policy.forward = types.MethodType(cls.forward, policy)  # type: ignore[method-assign]
        policy._sequence_filter = types.MethodType(cls._sequence_filter, policy)  # type: ignore[method-assign]

    return use


def epochs_against_revision(base: Path, config: TrainConfig, rounds: int, threads: int) -> dict[str, Any]:
    """One trainer, epochs alternating between REV's training forward and this tree's."""
    use = _swap_forward(base)
    dataset = generate_expert_dataset(get_task(config.task), config.dataset)
    with TemporaryDirectory() as tmp:
        trainer = DaggerTrainer(config.replace(threads=threads), Path(tmp), dataset=dataset, progress=False)
        torch.set_num_threads(threads)
        group = trainer._tensors(trainer.train_groups, key=-2)[0]
        outputs = []
        for baseline in (True, False):  # the same model, the same batch: the same actions?
            use(trainer.policy, baseline)
            with torch.no_grad():
                outputs.append(trainer.policy(group.features[:4], group.supports[:4], config.filter_form))
        times = _timed_epochs(
            trainer,
            {
                "baseline": lambda: use(trainer.policy, True),
                "after": lambda: use(trainer.policy, False),
            },
            rounds,
            alternate=True,
        )
    medians = {label: statistics.median(v) for label, v in times.items()}
    return {
        "runs_s": times,
        "median_s": medians,
        "after_over_baseline": medians["after"] / medians["baseline"],
        "max_abs_action_difference": float((outputs[0] - outputs[1]).abs().max()),
    }


def against_revision(
    revision: str, config: Path, rounds: int, threads: list[int], pipeline: Path | None, pipeline_threads: int
) -> dict[str, Any]:
    """Epoch times of ``revision`` and this tree, alternating process by process; then one pipeline each."""
    out: dict[str, Any] = {
        "baseline": short_commit(revision),
        "after": f"working tree at {short_commit()}",
        "config": str(config.relative_to(ROOT)),
        "epoch_of": "the 84 training trajectories of the expert dataset (no DAgger data)",
        "rounds": rounds,
    }
    with (
        tempfile.TemporaryDirectory() as scratch,
        revision_tree(revision, Path(scratch) / "baseline") as base,
    ):
        train_config = load_yaml_config(config, TrainConfig).replace(epoch_trajectories=None)
        for n in threads:
            entry = epochs_against_revision(base, train_config, 2 * rounds, n)
            out[f"epoch_threads_{n}"] = entry
            print(f"epoch, {n} thread(s), one process: {json.dumps(entry['median_s'])}", flush=True)
        for n in threads:
            runs: dict[str, list[float]] = {"baseline": [], "after": []}
            losses: dict[str, float] = {}
            for r in range(rounds):
                order = [("baseline", base), ("after", ROOT)]
                for label, tree in order if r % 2 == 0 else order[::-1]:
                    got = _in_tree(tree, config, n, 2)
                    runs[label] += got["epoch_s"]
                    losses[label] = got["val_loss"]
            medians = {label: statistics.median(v) for label, v in runs.items()}
            out[f"epoch_threads_{n}_processes"] = {
                "runs_s": runs,
                "median_s": medians,
                "after_over_baseline": medians["after"] / medians["baseline"],
                "val_loss_after_3_epochs": losses,
            }
            print(f"epoch, {n} thread(s), processes: {json.dumps(medians)}", flush=True)
        if pipeline is not None:
            seconds = {label: _in_tree(tree, pipeline, pipeline_threads, 0)["pipeline_s"]
                       for label, tree in (("baseline", base), ("after", ROOT))}  # fmt: skip
            out["pipeline"] = {
                "after": out["after"],
                "config": str(pipeline.relative_to(ROOT)),
                "threads": pipeline_threads,
                "seconds": seconds,
                "after_over_baseline": seconds["after"] / seconds["baseline"],
            }
            print(f"pipeline: {json.dumps(seconds)}", flush=True)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--baseline", help="compare this git revision with the tree (see above)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="with --baseline")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "flocking_ggnn.yaml")
    parser.add_argument("--pipeline", type=Path, default=None, help="also time this config's whole pipeline")
    parser.add_argument(
        "--pipeline-before", action="store_true", help="and the same pipeline with the old forward"
    )
    parser.add_argument(
        "--pipeline-threads", type=int, default=None, help="the pipeline's torch threads (default: config's)"
    )
    args = parser.parse_args()
    if args.baseline is not None:
        previous = (
            json.loads((RESULTS / "training.json").read_text())
            if (RESULTS / "training.json").is_file()
            else {}
        )
        earlier = previous.get("revision_ab", {})
        previous["revision_ab"] = against_revision(
            args.baseline,
            args.config.resolve(),
            args.rounds,
            args.threads,
            None if args.pipeline is None else args.pipeline.resolve(),
            args.pipeline_threads or 2,
        )
        now = previous["revision_ab"]
        if "pipeline" not in now and earlier.get("baseline") == now["baseline"]:
            now["pipeline"] = earlier.get("pipeline")  # a rerun without --pipeline keeps the last one
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "training.json").write_text(json.dumps(previous, indent=2))
        print(f"wrote {RESULTS / 'training.json'}")
        return 0
    config = load_yaml_config(args.config, TrainConfig)
    results: dict[str, Any] = {
        "machine": "2 cores",
        "config": str(args.config.relative_to(ROOT)),
        "epoch_of": "the 84 training trajectories of the expert dataset (no DAgger data)",
    }
    for threads in (1, 2):
        entry = epochs_side_by_side(config.replace(epoch_trajectories=None), args.rounds, threads)
        results[f"epoch_threads_{threads}"] = entry
        print(
            f"epoch, {threads} thread(s): before {entry['median_s']['before']:.2f} s, after "
            f"{entry['median_s']['after']:.2f} s ({entry['speedup']:.2f}x)",
            flush=True,
        )
    if args.pipeline is not None:
        pipeline = load_yaml_config(args.pipeline, TrainConfig)
        if args.pipeline_threads is not None:
            pipeline = pipeline.replace(threads=args.pipeline_threads)
        variants = [("after", None)] + ([("before", stepwise_forward)] if args.pipeline_before else [])
        for name, forward in variants:
            with TemporaryDirectory() as tmp:
                trainer = DaggerTrainer(pipeline, Path(tmp), progress=True)
                if forward is not None:
                    trainer.policy.forward = types.MethodType(forward, trainer.policy)  # type: ignore[method-assign]
                started = time.perf_counter()
                trainer.run()
                seconds = time.perf_counter() - started
            results[f"pipeline_{name}_s"] = seconds
            print(f"pipeline ({name}): {seconds:.0f} s", flush=True)
        results["pipeline_config"] = str(args.pipeline)
        results["pipeline_threads"] = pipeline.threads
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / "training.json"
    if path.is_file() and "revision_ab" in (kept := json.loads(path.read_text())):
        results["revision_ab"] = kept["revision_ab"]  # the other mode's result stays
    path.write_text(json.dumps(results, indent=2))
    print(f"wrote {RESULTS / 'training.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
