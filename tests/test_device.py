"""The device contract (docs/device.md), checked on a CPU-only machine for every registered method.

A tensor made without an explicit device is caught by running the loop with torch's default
device set to ``meta``: such a tensor becomes a meta tensor, and mixing it with the run's CPU
tensors fails. A host sync inside an update is caught by counting the Tensor methods that read
values back (``item``, ``tolist``, ``cpu``, ``numpy``, ``float()``, ``int()``, ``bool()``) when
called from the project's own code.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch

from harness.cli import main
from harness.config.registry import get_method, method_names
from harness.config.run_config import resolve
from harness.training.trainer import Trainer
from metacard.core.device import add_stats, autocast, fetch_means, resolve_device, restore_generator
from metacard.core.seeding import torch_stream
from tests.device_checks import default_device_meta, host_reads
from tests.helpers import smoke_trainer

METHODS = method_names()


def _trainer(method: str, env: str = "point-robot", **overrides: object) -> Trainer:
    """`smoke_trainer`'s loop, evaluating every iteration."""
    return smoke_trainer(method, env, overrides={"schedule.eval_every": 1, **overrides}).trainer


@pytest.mark.parametrize("method", METHODS)
def test_every_tensor_of_a_training_iteration_names_its_device(method: str) -> None:
    trainer = _trainer(method)
    try:
        with default_device_meta():
            [log] = trainer.run_iteration(time.perf_counter)  # collection, updates and a meta-test
    finally:
        trainer.close()
    assert log.evals, "the iteration must include a meta-test"
    train = {k: v for k, v in log.metrics.items() if k.startswith("train/")}
    assert train and all(np.isfinite(v) for v in train.values())


@pytest.mark.parametrize("method", ["metacard", "rl2", "varibad"])  # the SAC loop and both on-policy agents
def test_an_ml1_iteration_names_its_device_too(method: str) -> None:
    trainer = _trainer(method, "door-close")
    try:
        with default_device_meta():
            [log] = trainer.run_iteration(time.perf_counter)
    finally:
        trainer.close()
    assert log.evals
    train = {k: v for k, v in log.metrics.items() if k.startswith("train/")}
    assert train and all(np.isfinite(v) for v in train.values())


@pytest.mark.parametrize("method", METHODS)
def test_an_update_reads_nothing_back_to_the_host(method: str) -> None:
    trainer = _trainer(method)
    try:
        trainer.run_iteration(time.perf_counter)  # fills the buffers / gives the agent a trial batch
        agent = trainer.agent
        if get_method(method).family == "off-policy":
            batch = trainer.sample_batch()
            with host_reads() as calls:
                stats = agent.update(batch)
        else:
            trials, _ = trainer.collect(trainer.sample_tasks())
            with host_reads() as calls:
                stats = agent.learn(trials, trainer.cfg.schedule.num_epochs, trainer.cfg.schedule.num_minibatches)
    finally:
        trainer.close()
    assert calls == []
    assert stats and all(isinstance(v, (torch.Tensor, float)) for v in stats.values())
    assert all(v.shape == (1,) for v in stats.values() if isinstance(v, torch.Tensor))  # [K]: one value per seed


@pytest.mark.parametrize("method", METHODS)
def test_the_same_seed_gives_identical_metrics_on_the_cpu(method: str) -> None:
    runs = []
    for _ in range(2):
        trainer = _trainer(method)
        try:
            [log] = trainer.run_iteration(lambda: 0.0)
        finally:
            trainer.close()
        runs.append({k: v for k, v in log.metrics.items() if not k.startswith("time/")})
    assert runs[0] == runs[1]


def test_stats_are_summed_on_the_device_and_fetched_as_means() -> None:
    sums: dict = {}
    add_stats(sums, {"a": torch.tensor(1.0), "w": 0.5})
    add_stats(sums, {"a": torch.tensor(3.0), "w": 0.5})
    assert isinstance(sums["a"], torch.Tensor)
    assert fetch_means(sums, 2, prefix="train/") == {"train/a": 2.0, "train/w": 0.5}


def test_devices_resolve_and_unavailable_ones_are_refused() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda:0" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="unknown device 'gpu0'"):
        resolve_device("gpu0")
    with pytest.raises(ValueError, match="unsupported device 'meta'"):
        resolve_device("meta")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda:1")


COMMANDS = {
    "run": ["run", "--method", "pearl", "--env", "point-robot"],
    "study": ["study", "ablation", "--envs", "point-robot", "--seeds", "0"],
    "tune": ["tune", "--env", "point-robot", "--trials", "1"],
}


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
@pytest.mark.parametrize("command", COMMANDS)
def test_cli_refuses_cuda_without_cuda_in_one_line(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # tune's default Optuna storage would land in the cwd
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    extra = ["--checkpoint-dir", str(tmp_path / "ck")] if command != "tune" else []
    assert main([*COMMANDS[command], "--device", "cuda", "--tracking-uri", uri, *extra, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("harness: error: device 'cuda' requested but this machine has no CUDA device")
    assert len(err.splitlines()) == 1
    assert list(tmp_path.iterdir()) == []  # refused before any store, study or checkpoint was created


def test_device_is_not_in_the_config_hash_but_precision_is() -> None:
    fp32 = resolve("pearl", "point-robot")
    bf16 = resolve("pearl", "point-robot", precision="bf16")
    assert fp32.config_hash != bf16.config_hash and "precision" in fp32.params()
    assert not any("device" in k for k in fp32.params())
    with pytest.raises(ValueError, match="rl2 .on-policy PPO. runs in fp32"):
        resolve("rl2", "point-robot", precision="bf16")
    with pytest.raises(ValueError, match="unknown precision 'fp16'"):
        resolve("pearl", "point-robot", precision="fp16")


def test_a_bf16_iteration_trains_fp32_weights_with_finite_losses() -> None:
    trainer = _trainer("metacard")
    trainer.cfg = resolve("metacard", "point-robot", budget="smoke", precision="bf16")
    try:
        [log] = trainer.run_iteration(time.perf_counter)
    finally:
        trainer.close()
    assert all(p.dtype == torch.float32 for p in trainer.agent.critic.parameters())
    assert np.isfinite(log.metrics["train/loss/critic"]) and np.isfinite(log.metrics["train/loss/encoder"])
    with autocast(torch.device("cpu"), "bf16"):
        assert (torch.ones(2, 3) @ torch.ones(3, 2)).dtype == torch.bfloat16


def test_a_generator_state_of_another_device_type_reseeds_deterministically() -> None:
    same = torch_stream(0, "x")
    restore_generator(same, torch_stream(0, "y").get_state())
    assert torch.equal(torch.rand(3, generator=same), torch.rand(3, generator=torch_stream(0, "y")))
    foreign = torch.arange(16, dtype=torch.uint8)  # a CUDA (Philox) state has 16 bytes, a CPU one 5056
    a, b = torch_stream(0, "x"), torch_stream(0, "x")
    restore_generator(a, foreign)
    restore_generator(b, foreign.clone())
    assert torch.equal(torch.rand(3, generator=a), torch.rand(3, generator=b))
    assert not torch.equal(torch.rand(3, generator=torch_stream(0, "x")), torch.rand(3, generator=a))


def test_a_run_records_its_device_and_resumes_on_another_device_name(mlflow_uri: str, tmp_path: Path) -> None:
    from mlflow.tracking import MlflowClient

    from harness.run import RunOptions, run

    cfg = resolve("pearl", "point-robot", overrides={"schedule.num_iterations": 2})
    stop = RuntimeError("stop after the first iteration")

    def first_only(log) -> None:
        if log.iteration == 1:
            raise stop

    with pytest.raises(RuntimeError, match="stop after"):
        run(cfg, RunOptions(mlflow_uri, "dev", tmp_path / "ck", progress=False, on_iteration=first_only))
    out = run(cfg, RunOptions(mlflow_uri, "dev", tmp_path / "ck", progress=False, device="auto"))
    assert out.status == "resumed-finished"
    info = MlflowClient(mlflow_uri).get_run(out.run_id).data
    assert info.params["device"] == "cpu" and info.tags["device"] == str(resolve_device("auto"))
    assert info.tags["tf32"] == "false"


def test_a_bf16_tuning_study_resolves_bf16_runs_under_its_own_name_and_signature() -> None:
    from harness.studies.tuning.space import TuneSpec

    fp32, bf16 = TuneSpec("metacard", ("point-robot",)), TuneSpec("metacard", ("point-robot",), precision="bf16")
    assert (
        bf16.config("point-robot", 0, {}).precision == "bf16" and fp32.config("point-robot", 0, {}).precision == "fp32"
    )
    assert bf16.default_study_name() == fp32.default_study_name() + "-bf16"
    assert "precision" not in fp32.signature() and bf16.signature()["precision"] == "bf16"
