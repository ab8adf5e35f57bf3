"""What a new user sees of the CLI: --print-config, --version, help with defaults, choices and
examples on every flag, variants in `harness list`, one progress convention, one-line errors for
malformed tracking URIs and for a --set that one method of a study refuses."""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
from importlib.metadata import version
from pathlib import Path

import pytest

from harness import cli
from harness.config.budgets import BUDGETS
from harness.config.registry import get_method, method_names
from harness.config.run_config import resolve
from harness.suites import ALL_ENVS
from metacard.core.config import json_hash, to_json

RUN = ["run", "--method", "pearl", "--env", "point-robot"]


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    return err


def test_print_config_is_one_json_document_with_its_hash_and_touches_nothing(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    store = tmp_path / "store" / "mlflow.db"
    argv = [*RUN, "--set", "schedule.num_iterations=7", "--tracking-uri", f"sqlite:///{store}"]
    assert cli.main([*argv, "--print-config", "--checkpoint-dir", str(tmp_path / "ck")]) == 0
    out = capsys.readouterr().out
    doc = json.loads(out)  # the whole of stdout is one document
    cfg = resolve("pearl", "point-robot", overrides={"schedule.num_iterations": "7"})
    assert doc["config_hash"] == cfg.config_hash
    assert doc["schedule"]["num_iterations"] == 7 and doc["method"] == "pearl"
    # the hash inside is the hash of the rest of the document
    assert (
        json_hash(json.dumps({k: v for k, v in doc.items() if k != "config_hash"}, sort_keys=True))
        == doc["config_hash"]
    )
    assert json.loads(to_json(cfg)) == {k: v for k, v in doc.items() if k != "config_hash"}
    assert list(tmp_path.iterdir()) == []  # no store, no checkpoint folder, nothing in the cwd

    # --dry-run prints the same document, then the totals
    assert cli.main([*argv, "--dry-run"]) == 0
    dry = capsys.readouterr().out
    first, end = json.JSONDecoder().raw_decode(dry)
    assert first == doc and "total env steps:" in dry[end:] and "total gradient steps:" in dry[end:]
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(SystemExit) as usage:  # argparse's own refusal: one line, exit 2
        cli.main([*argv, "--dry-run", "--print-config"])
    assert usage.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_version_names_the_package_version_and_the_git_commit(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        cli.main(["--version"])
    assert done.value.code == 0
    sha = subprocess.run(
        ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=Path(cli.__file__).parent, check=True
    ).stdout.strip()
    assert capsys.readouterr().out.strip() == f"harness (metacard-bench) {version('metacard-bench')}, git {sha}"


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def _flags(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))]


def test_every_flag_has_help_and_shows_its_default_and_every_subcommand_has_examples() -> None:
    parser = cli._parser()
    subs = _subparsers(parser)
    assert set(subs) == {"run", "tune", "study", "list", "envs", "reproduce", "embed"}
    for name, sub in [("harness", parser), *subs.items()]:
        text = sub.format_help()
        assert "examples:" in (sub.epilog or ""), f"{name} has no examples epilog"
        for action in _flags(sub):
            flag = "/".join(action.option_strings) or action.dest
            assert action.help and action.help.strip(), f"{name} {flag} has no help text"
            if "(default" in action.help or action.required or not action.option_strings:
                continue  # spelled out by hand (a list, or a None that means "computed from ..."), or none
            assert action.default is not None, f"{name} {flag} does not say what its None default means"
            if action.default is not False and action.default != [] and action.default is not argparse.SUPPRESS:
                assert f"(default: {action.default})" in " ".join(text.split()), f"{name} {flag} hides its default"


def test_name_flags_list_every_registered_choice() -> None:
    subs = _subparsers(cli._parser())
    variants = {v for m in method_names() for v in get_method(m).variants}
    for sub, flags in [("run", ("method", "env", "budget", "variant")), ("tune", ("method", "env", "budget"))]:
        helps = {a.dest: a.help for a in _flags(subs[sub])}
        for dest, names in [("method", method_names()), ("env", ALL_ENVS), ("budget", BUDGETS)]:
            assert all(n in helps[dest] for n in names), f"{sub} --{dest} omits a choice"
        if "variant" in flags:
            assert all(v in helps["variant"] for v in variants)
    study = {a.dest: a.help for a in _flags(subs["study"])}
    assert all(n in study["methods"] for n in method_names()) and all(v in study["variants"] for v in variants)


def test_every_epilog_example_parses() -> None:
    parser = cli._parser()
    examples = [
        line.strip()
        for sub in [parser, *_subparsers(parser).values()]
        for line in (sub.epilog or "").splitlines()
        if line.strip().startswith("harness ")
    ]
    assert len(examples) >= 14
    for line in examples:
        argv = shlex.split(line.split("#")[0].split(">")[0])[1:]
        if argv[-1] in ("--help",):
            continue
        parser.parse_args(argv)  # an out-of-date example exits 2 here


def test_list_prints_each_methods_variants(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out.splitlines()
    rows = {line.split()[0]: line.split()[1:] for line in out[1 : 1 + len(method_names())]}
    assert rows == {m: list(get_method(m).variants) for m in method_names()}
    assert "no-lcard" in rows["metacard"] and rows["pearl"] == ["default"]
    assert out[-1] == f"budgets: {' '.join(BUDGETS)}"


@pytest.mark.parametrize("command", [RUN, ["study", "tsne"], ["tune", "--env", "point-robot", "--trials", "1"]])
def test_progress_is_on_only_when_stderr_is_a_terminal(command: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    parser = cli._parser()
    for tty, flag, expected in [(False, [], False), (True, [], True), (True, ["--no-progress"], False)]:
        monkeypatch.setattr("sys.stderr.isatty", lambda tty=tty: tty)
        assert cli._progress(parser.parse_args([*command, *flag])) is expected
    assert cli._progress(parser.parse_args([*command, "--progress"])) is True


@pytest.mark.parametrize(
    ("uri", "needle"),
    [
        ("foo://bar", "unsupported tracking URI scheme 'foo'"),
        ("sqlite:/x", "a database URI starts sqlite://"),
        ("sqlite://", "a SQLite file is sqlite:///path"),
        ("sqlite:///", "no database file after sqlite:///"),
        ("http://", "no host"),
        ("https://:5000", "no host"),
        ("http://[::1", "Invalid IPv6 URL"),
        ("mlflow.db", "has no scheme"),
    ],
)
def test_malformed_tracking_uris_are_one_line_before_anything_is_built(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, uri: str, needle: str
) -> None:
    monkeypatch.chdir(tmp_path)
    for command in (
        [*RUN, "--checkpoint-dir", "ck"],
        ["study", "paper_table", "--methods", "pearl", "--envs", "point-robot", "--seeds", "0", "--workers", "1"],
        ["tune", "--env", "point-robot", "--trials", "1"],
    ):
        err = _one_line_error(capsys, [*command, "--tracking-uri", uri])
        assert err.startswith("harness: error: ") and needle in err, err
    assert list(tmp_path.iterdir()) == []  # no store, checkpoint, optuna.db or report folder


def test_a_set_refused_by_one_method_of_a_study_names_it(
    capsys: pytest.CaptureFixture[str], mlflow_uri: str, tmp_path: Path
) -> None:
    study = ["study", "paper_table", "--envs", "point-robot", "--seeds", "0", "--tracking-uri", mlflow_uri]
    argv = [*study, "--methods", "metacard", "pearl", "--set", "algo.lam=0.5", "--out", str(tmp_path / "out")]
    err = _one_line_error(capsys, argv)
    assert err.startswith("harness: error: method pearl: unknown config key 'algo.lam'")
    err = _one_line_error(capsys, [*study, "--methods", "pearl", "metacard", "--variants", "no-lcard"])
    assert "method pearl: unknown variant 'no-lcard'" in err
    # one method: its own message, as harness run gives it
    err = _one_line_error(capsys, [*study, "--methods", "pearl", "--set", "algo.lam=0.5"])
    assert err.startswith("harness: error: unknown config key 'algo.lam'")
    assert not (tmp_path / "out").exists()
