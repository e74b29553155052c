"""``experiments.train`` as a program: its flags (generated from Config), its refusals of
bad input (one line, no traceback), the demo, and run-folder naming.

The refusals run in ONE subprocess that parses and runs many command lines in turn (the
flags of ``train`` and ``benchmark`` cannot live in one process); the demo is the one
end-to-end subprocess run here (the SIGKILL-resume run is in test_robustness).
"""

from __future__ import annotations

import dataclasses
import json
import os
import types

import h5py
import pytest
import numpy as np

from mimoq_jax import strict_json
from mimoq_jax.config import Config
from mimoq_jax.run import RunFolder, default_folder
from tests.conftest import TINY, run_train
from tests.programs import run_programs
from tests.random_data import random_action_dataset

def _bad_file(path, **overrides):
    data = random_action_dataset("Hopper-v5", 200, seed=1)
    data.update(overrides)
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            if value is not None:
                f[key] = value
    return path


def test_bad_input_is_one_line_and_no_traceback(hopper_file, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    obs = random_action_dataset("Hopper-v5", 200, seed=1)["observations"]
    obs[5, 2] = np.nan
    bad = {"missing_key": _bad_file(tmp_path / "missing.hdf5", rewards=None),
           "nan": _bad_file(tmp_path / "nan.hdf5", observations=obs),
           "not_hdf5": tmp_path / "text.hdf5"}
    bad["not_hdf5"].write_text("not an hdf5 file\n")
    data = ["--env=hopper-random", f"--dataset={hopper_file}", *TINY]
    never = tmp_path / "never"
    held = RunFolder(tmp_path / "held")
    held.open({"held": True}, {})
    cases = {
        "hidden=abc": ([*data, "--hidden=abc"], "--hidden: expected comma-separated integers"),
        "K=0": ([*data, "--K=0"], "K (num_members) must be >= 1"),
        "K=abc": ([*data, "--K=abc"], "--K=abc"),
        "gamma": ([*data, "--gamma=1.5"], "gamma must lie in (0, 1]"),
        "beta": ([*data, "--beta=-1"], "beta must be >= 0"),
        "split": ([*data, "--batching=split", "--batch_size=30", "--K=4"], "divisible by K"),
        "env": (["--env=hopper-mediocre", *TINY], "hopper-medium"),
        "sweep_abc": ([*data, "--sweep_beta=0,abc"], "--sweep_beta: expected"),
        "sweep_K": (["--env=hopper-random", f"--dataset={hopper_file}", "--sweep_K=2,x"],
                    "--sweep_K: expected"),
        "K_and_sweep_K": ([*data, "--sweep_K=2,3"], "--K and --sweep_K: give one"),
        "sweep_other_algo": ([*data, "--sweep_eta=0,1"], "--algo=mimoq has no eta"),
        "critic": ([*data, "--critic=ensemble"], "unknown command line flag 'critic'"),
        "steps": ([*data, "--steps=0"], "--steps must be >= 1"),
        "out_file": ([*data, f"--out={blocker}"], "is a file"),
        "out_under_file": ([*data, f"--out={blocker / 'run'}"], "a_file"),
        "out_foreign": ([*data, f"--out={foreign}"], "not a run folder"),
        "missing_key": (["--env=hopper-random", f"--dataset={bad['missing_key']}", *TINY],
                        "missing key 'rewards'"),
        "nan": (["--env=hopper-random", f"--dataset={bad['nan']}", *TINY], "nan"),
        "not_hdf5": (["--env=hopper-random", f"--dataset={bad['not_hdf5']}", *TINY], "hdf5"),
        "obs_size": (["--env=halfcheetah-random", f"--dataset={hopper_file}", *TINY], "11"),
        # a folder another process holds (this test's): refused naming it, untouched
        "busy": ([*data, f"--out={held.path}"], f"in use by another run (pid {os.getpid()}"),
        # the other programs, after train's cases (one program's flags at a time)
        "bench_ks_abc": (["benchmark", "--ks=abc"], "--ks: expected comma-separated integers"),
        "bench_ks_0": (["benchmark", "--ks=0"], "--ks: every value must be >= 1"),
        "bench_sections": (["benchmark", "--sections=foo"], "--sections: unknown ['foo']"),
        "bench_variants": (["benchmark", "--variants=tile"], "--variants: unknown ['tile']"),
        "collect_env": (["collect", "--env=ant"], "--env=ant: value should be one of"),
    }
    argvs = [argv if argv[0] in ("benchmark", "collect") or any(
        a.startswith("--out") for a in argv) else [*argv, f"--out={never}"]
        for argv, _ in cases.values()]
    before = sorted(p.name for p in held.path.iterdir())
    for (name, (_, expect)), got in zip(cases.items(), run_programs(argvs)):
        lines = got["stderr"].strip().splitlines()
        assert got["code"] == 2, (name, got)
        assert len(lines) == 1 and lines[0].startswith("error:"), (name, got["stderr"])
        assert expect.lower() in lines[0].lower(), (name, lines[0])
    assert not never.exists()
    assert sorted(p.name for p in held.path.iterdir()) == before
    assert json.loads(held.config_path.read_text())["identity"] == {"held": True}
    held.close()


def test_every_config_field_is_a_flag_with_its_default():
    cases = [["PROBE"], ["PROBE", "--no_entropy_bonus", "--log_std_min=-4"]]
    default, given = run_programs(cases)
    for field in dataclasses.fields(Config):
        assert field.name in default["config"], field.name
        want = field.default
        shown = default["config"][field.name]
        assert shown == (str([str(v) for v in want]) if isinstance(want, tuple)
                         else str(want)), field.name
    assert given["config"]["entropy_bonus"] == "False"
    assert given["config"]["log_std_min"] == "-4.0"


def test_default_folders_keep_demo_and_real_data_apart():
    cfg = Config(num_members=5)
    spec = types.SimpleNamespace(name="hopper-medium-replay")
    demo = types.SimpleNamespace(spec=spec, source="demo", identity={"sha256": "a" * 16})
    real = types.SimpleNamespace(spec=spec, source="d4rl", identity={"sha256": "b" * 16})
    file_a = types.SimpleNamespace(spec=spec, source="file", identity={"sha256": "c" * 16})
    file_b = types.SimpleNamespace(spec=spec, source="file", identity={"sha256": "d" * 16})
    names = {default_folder(d, cfg, 0) for d in (demo, real, file_a, file_b)}
    assert len(names) == 4
    assert default_folder(demo, cfg, 0).name == "hopper-medium-replay-demo-mimoq-K5-s0"


def test_demo_with_two_intervals_and_nothing_else(tmp_path):
    """``--steps=100 --eval_every=50`` and no other flag: the demo runs, evaluates at
    50 and 100, compares with the data and writes its learning curve. (A short run: what
    is checked is the program's output, not learning.)"""
    out = tmp_path / "demo"
    proc = run_train("--steps=100", "--eval_every=50", f"--out={out}", timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    first = proc.stdout.splitlines()[0]
    assert first.startswith("demo:") and "--env=" in first
    evals = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in evals] == [50, 100]
    assert "the demo data's own episodes score 4.1" in proc.stdout
    assert (out / "learning_curves.png").stat().st_size > 10_000  # plot's name too
    config = json.loads((out / "config.json").read_text())
    assert config["source"] == "demo"
    # the settings the run used: the demo's where no flag was given, not the defaults
    assert {k: config["flags"][k] for k in ("steps", "eval_every", "eval_episodes",
                                            "checkpoint_every")} == {
        "steps": 100, "eval_every": 50, "eval_episodes": 5, "checkpoint_every": 5000}
    assert "Traceback" not in proc.stderr
    assert "nan" not in proc.stdout.lower()  # no "nan upd/s" before a chunk is timed
    for path in out.rglob("*.json*"):  # strict JSON, every line of every file
        for line in path.read_text().splitlines() if path.suffix == ".jsonl" else [
                path.read_text()]:
            strict_json.loads(line)


def test_tensorboard_writer_writes_every_numeric_record_field(tmp_path):
    pytest.importorskip("tensorboardX")
    import struct

    from tensorboardX.proto import event_pb2

    from experiments.train_report import TensorBoardWriter

    writer = TensorBoardWriter(tmp_path)
    writer.write("train", [{"step": 10, "run": "beta=1", "seed_index": 0, "row": 0,
                            "diverged": False, "train/critic_loss": 2.5,
                            "diag/q_heads": [1.0, 2.0], "hparams": {"beta": 1.0}}])
    writer.close()
    (path,) = (tmp_path / "tensorboard" / "beta=1" / "seed0").glob("events.out.tfevents.*")
    data, tags = path.read_bytes(), {}
    while data:  # TFRecord framing: length, crc, payload, crc
        (length,) = struct.unpack("<Q", data[:8])
        event = event_pb2.Event.FromString(data[12:12 + length])
        data = data[16 + length:]
        for v in event.summary.value:
            tags[v.tag] = (event.step, v.simple_value)
    assert tags == {"train/train/critic_loss": (10, 2.5), "train/diag/q_heads/0": (10, 1.0),
                    "train/diag/q_heads/1": (10, 2.0)}


def test_the_interrupt_message_says_what_is_on_disk(tmp_path):
    from experiments.train_report import interrupted_message
    from mimoq_jax.chunks import Interrupted
    empty = interrupted_message(KeyboardInterrupt(), None)
    assert "no checkpoint yet (stopped during start-up)" in empty
    folder = RunFolder(tmp_path / "run")
    assert "no checkpoint yet" in interrupted_message(
        Interrupted(0, "SIGINT", None), folder.path)
    folder.save_checkpoint(300, {"w": np.zeros(2)}, {"step": 300})
    said = interrupted_message(Interrupted(300, "SIGTERM", 300), folder.path)
    assert said.startswith("interrupted at step 300: newest checkpoint at step 300")
