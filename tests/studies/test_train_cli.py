"""``hjbtk train``: bad input exits 2 with one line, nothing lost on disk; a tiny end-to-end run.

The end-to-end run uses the same small configuration as tests/rl/test_ppo.py (through a JSON
preset), so in one pytest process it reuses that module's compiled trainer.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from rl.ppo import PPOConfig
from rl.train_loop import read_tensorboard
from studies.cli.main import build_parser, main
from studies.cli.commands import train

SMALL = dict(backend="positional", num_envs=16, num_steps=16, minibatch_size=128, num_epochs=4,
             hidden_sizes=[64, 64], updates_per_chunk=3, learning_rate=1e-3)


def _run(argv, capsys):
    rc = main(argv)
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


@pytest.mark.parametrize("argv, match", [
    (["--env", "walker", "--critic", "td"], "unknown env 'walker'"),
    (["--env", "hopper", "--critic", "dqn"], "unknown critic 'dqn'"),
    (["--env", "hopper", "--critic", "beta-dtd", "--beta", "1.5"], "beta must be in [0, 1]"),
    (["--env", "hopper", "--critic", "td", "--noise", "-0.1"], "noise must be"),
    (["--env", "hopper", "--critic", "td", "--noise-target", "action"], "unknown noise_target"),
    (["--env", "hopper", "--critic", "td", "--seeds", "0"], "--seeds must be >= 1"),
    (["--env", "hopper", "--critic", "td", "--timesteps", "0"], "--timesteps must be >= 1"),
    (["--env", "hopper", "--critic", "td", "--backend", "bullet"], "unknown backend"),
    (["--critic", "td"], "--env and --critic are required"),
    (["--resume"], "no checkpoint"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, argv, match):
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    rc, _, err = _run(["train", *argv, "--out", str(out)], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hjbtk: error:") and match in lines[0], err
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    assert (out / "keep.txt").read_text() == "precious"


def test_train_end_to_end_and_resume(tmp_path, capsys):
    preset = tmp_path / "small.json"
    preset.write_text(json.dumps(SMALL))
    out = tmp_path / "run"
    argv = ["train", "--env", "hopper", "--critic", "td", "--seeds", "2", "--timesteps", "9216",
            "--preset", str(preset), "--quiet", "--out", str(out)]
    rc, stdout, _ = _run(argv, capsys)
    assert rc == 0 and stdout.startswith("done: final return")
    for name in ("returns.csv", "returns_seed0.csv", "returns_seed1.csv", "train.json", "returns.png"):
        assert (out / name).is_file()
    assert (out / "returns.csv").read_text().splitlines()[0] == "x,mean,std,n_seeds"
    record = json.loads((out / "train.json").read_text())
    assert record["config"]["num_envs"] == 16 and record["config"]["num_seeds"] == 2

    # a second fresh run into the same folder is refused, the run is kept
    before = (out / "returns.csv").read_text()
    rc, _, err = _run(argv, capsys)
    assert rc == 2 and "already holds" in err
    assert (out / "returns.csv").read_text() == before

    # --resume of a finished run reads its config from the checkpoint and has nothing left to do
    rc, stdout, _ = _run(["train", "--resume", "--quiet", "--out", str(out)], capsys)
    assert rc == 0 and stdout.startswith("done")
    assert (out / "returns.csv").read_text() == before
    # flags that contradict the checkpoint are refused
    rc, _, err = _run(["train", "--resume", "--critic", "beta-dtd", "--out", str(out)], capsys)
    assert rc == 2 and "differ" in err


def test_preset_file_naming_env_and_critic_needs_no_flags(tmp_path, capsys):
    # hjbtk tune writes incumbent.json with env and critic inside; --preset FILE alone must do.
    preset = tmp_path / "incumbent.json"
    preset.write_text(json.dumps({**SMALL, "env": "hopper", "critic": "td"}))
    out = tmp_path / "run"
    rc, stdout, err = _run(["train", "--preset", str(preset), "--seeds", "2", "--timesteps", "9216",
                            "--quiet", "--out", str(out)], capsys)
    assert rc == 0, err
    record = json.loads((out / "train.json").read_text())
    assert (record["config"]["env"], record["config"]["critic"]) == ("hopper", "td")


def test_train_help_lists_every_ppo_config_field_with_the_paper_value(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for f in dataclasses.fields(PPOConfig):
        assert "--" + f.name.replace("_", "-") in text, f.name
    assert "--seeds" in text and "--timesteps" in text and "--no-anneal-lr" in text
    assert "Passes over the batch per update. [paper preset: Table 3, TD/β-dTD: hopper 7/19," in text
    assert "[paper preset: 64]" in text  # num_envs


def test_generated_flags_override_the_preset(tmp_path, capsys):
    argv = ["train", "--env", "hopper", "--critic", "beta-dtd", "--num-epochs", "3", "--hidden-sizes", "32", "16",
            "--no-anneal-lr", "--seeds", "2", "--out", str(tmp_path)]
    args = build_parser(argv).parse_args(argv)
    cfg = train._config(args)
    assert (cfg.num_epochs, cfg.hidden_sizes, cfg.anneal_lr, cfg.num_seeds) == (3, (32, 16), False, 2)
    assert cfg.beta == 0.572 and cfg.minibatch_size == 256  # the rest from Table 3 (hopper, β-dTD)
    # --ppo-settings td: TD's column, β still the critic's own.
    argv = ["train", "--env", "hopper", "--critic", "beta-dtd", "--ppo-settings", "td", "--out", str(tmp_path)]
    cfg = train._config(build_parser(argv).parse_args(argv))
    assert (cfg.beta, cfg.num_epochs, cfg.minibatch_size, cfg.learning_rate) == (0.572, 7, 512, 1.18e-3)


def test_train_writes_tensorboard_scalars(tmp_path, capsys):
    preset = tmp_path / "small.json"
    preset.write_text(json.dumps(SMALL))
    out = tmp_path / "run"
    rc, _, err = _run(["train", "--env", "hopper", "--critic", "td", "--seeds", "2", "--timesteps", "9216",
                       "--preset", str(preset), "--quiet", "--log", "tensorboard", "--out", str(out)], capsys)
    assert rc == 0, err
    scalars = read_tensorboard(out / "tensorboard")
    chunks = [int(line.split(",")[0]) for line in (out / "returns.csv").read_text().splitlines()[1:]]
    for tag in ("train/policy_loss", "train/value_loss", "train/approx_kl", "train/grad_norm",
                "train/entropy", "train/value_mean", "train/value_std", "perf/steps_per_second"):
        assert [step for step, _ in scalars[tag]] == chunks, tag
    means = {int(line.split(",")[0]): float(line.split(",")[1])
             for line in (out / "returns.csv").read_text().splitlines()[1:]}
    finite = {x: m for x, m in means.items() if np.isfinite(m)}  # chunks after some seed's first episode
    assert finite and [step for step, _ in scalars["return/mean"]] == list(finite)
    assert np.allclose([v for _, v in scalars["return/mean"]], list(finite.values()), rtol=1e-5)
