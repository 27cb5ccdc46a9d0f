"""``hjbtk train --log wandb``: an offline W&B run in OUT/wandb, read back from its run file."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("wandb", reason="the [wandb] extra is not installed")

from rl import loggers  # noqa: E402
from studies.cli.main import main  # noqa: E402

# The flags of tests/rl/test_eval_episodes.py: in one pytest process the compiled chunk is shared.
SMALL = ["--num-envs", "8", "--num-steps", "16", "--minibatch-size", "64", "--num-epochs", "1",
         "--updates-per-chunk", "2", "--timesteps", "512", "--seeds", "2"]


def test_train_logs_every_chunk_to_an_offline_wandb_run(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("WANDB_MODE", raising=False)  # the default must be offline
    monkeypatch.setenv("WANDB_SILENT", "true")
    out = tmp_path / "run"
    rc = main(["train", "--env", "sde:lq2d", "--critic", "td", *SMALL, "--log", "wandb", "--quiet",
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    files = loggers.run_files(out)
    assert len(files) == 1 and files[0].parent.name.startswith("offline-run-")
    scalars = loggers.read_wandb(files[0])
    header, *rows = (out / "returns_seed1.csv").read_text().splitlines()
    cols = header.split(",")
    x = [int(r.split(",")[0]) for r in rows]
    for name in ("value_loss", "policy_loss", "entropy"):
        logged = scalars[f"train/{name}"]
        assert [step for step, _ in logged] == x, name
        seed_means = np.mean([[float(r.split(",")[cols.index(name)]) for r in
                               (out / f"returns_seed{k}.csv").read_text().splitlines()[1:]] for k in (0, 1)], axis=0)
        np.testing.assert_allclose([v for _, v in logged], seed_means, rtol=1e-6)
    assert [step for step, _ in scalars["perf/steps_per_second"]] == x
    assert all(v > 0 for _, v in scalars["perf/steps_per_second"])
    assert (out / "wandb" / "run_id").read_text().strip() in files[0].name


def test_wandb_reader_names_the_extra_when_missing(monkeypatch):
    monkeypatch.setattr(loggers, "available", lambda: False)
    with pytest.raises(ValueError, match=r"\[wandb\] extra"):
        loggers.check_available()
