"""What a user of click tools expects: --version, documented exit codes, one-line errors with a
suggestion, -q / -v."""

import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

PIPELINE = str(Path(sys.executable).parent / "pipeline")
REPO = Path(__file__).resolve().parents[1]


def _run(*args, **kw):
    return subprocess.run([PIPELINE, *args], capture_output=True, text=True, timeout=300, **kw)


def _one_error_line(run) -> str:
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, run.stderr
    assert lines[0].startswith("Error: "), lines[0]
    return lines[0]


def test_version_names_the_package_version_and_the_commit():
    run = _run("--version")
    assert run.returncode == 0
    assert f"(viewbridge {metadata.version('viewbridge')}, commit " in run.stdout
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # a checkout (CI's clean clone): the commit is the checkout's
        assert head.stdout.strip() in run.stdout


def test_a_user_error_exits_1_with_one_line_that_names_the_real_root(tmp_path):
    city = tmp_path / "root" / "Seattle"
    (city / "panorama").mkdir(parents=True)
    run = _run("prepare", "--dataset", "vigor", "--root", str(city), "--out", str(tmp_path / "out"))
    assert run.returncode == 1
    assert f"the dataset root is {tmp_path / 'root'}" in _one_error_line(run)


@pytest.mark.slow
def test_a_typo_in_a_setting_gets_the_closest_name(tmp_path):
    for setting, suggestion in (("shard_sise=5", "did you mean 'shard_size'"),
                                ("pano.heigth=512", "did you mean 'height'"),
                                ("sat.fill=mosiac", "did you mean 'mosaic'")):
        run = _run("prepare", "--dataset", "vigor", "--root", str(tmp_path), "--out", str(tmp_path / "o"),
                   "--set", setting)
        assert run.returncode == 1 and suggestion in _one_error_line(run)
    run = _run("prepare", "--dataset", "vigor", "--root", str(tmp_path), "--out", str(tmp_path / "o"),
               "--set", "shard_size=abc")
    assert run.returncode == 1 and "shard_size = 'abc': expected an integer" in _one_error_line(run)


def test_usage_errors_exit_2_and_weights_for_a_stage_not_run_are_refused(tmp_path):
    run = _run("prepare", "--dataset", "vigor", "--root", str(tmp_path), "--out", str(tmp_path / "o"),
               "--dinov2", str(tmp_path / "weights"))
    assert run.returncode == 2
    assert "--dinov2" in run.stderr and "does not run the dinov2 stage" in run.stderr
    assert "--stages images,dinov2" in run.stderr
    assert _run("prepare", "--no-such-option").returncode == 2


@pytest.mark.parametrize("verbose", [False, True])
def test_an_internal_error_exits_70_with_one_line_and_the_traceback_only_under_v(tmp_path, verbose):
    """A bug (here an exception that is no UserError, injected into a command) is not a user error."""
    argv = ["pipeline", *(["-v"] if verbose else []), "verify", str(tmp_path / "m.json")]
    script = ("import sys, pipeline.cli as cli, pipeline.commands.verify as v\n"
              "def broken(*a, **k):\n    raise KeyError('index_row')\n"
              "v.verify = broken\n"
              f"sys.argv = {argv!r}\n"
              "cli.entry()\n")
    (tmp_path / "m.json").write_text("{}")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert run.returncode == 70, run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("Error: internal error, a bug (KeyError: 'index_row')") and "with -v" in last
    assert ("Traceback (most recent call last)" in run.stderr) == verbose


def test_quiet_prints_nothing_but_keeps_the_exit_code(small_dataset):
    manifest = str(small_dataset / "manifest.json")
    loud, quiet = _run("verify", manifest), _run("-q", "verify", manifest)
    assert loud.returncode == quiet.returncode == 0
    assert "samples" in loud.stdout and quiet.stdout == "" and quiet.stderr == ""


def test_help_documents_the_exit_codes_and_every_option_has_help():
    import click

    from pipeline.cli import main

    assert "Exit codes: 0 done; 1 a user error" in " ".join(_run("--help").stdout.split())
    def commands(group, prefix=""):
        for name, command in group.commands.items():
            yield f"{prefix}{name}", command
            if isinstance(command, click.Group):
                yield from commands(command, f"{prefix}{name} ")

    missing = [f"{name} {param.opts[0]}" for name, command in commands(main) for param in command.params
               if isinstance(param, click.Option) and not param.help and not param.hidden]
    assert not missing, f"options without help: {missing}"


def test_configs_by_name_or_path(tmp_path):
    from pipeline.commands.training import train_config
    from pipeline.settings.config import load_config

    assert load_config("vigor", "vigor-fg2")["sat"]["fit"] == "tile"
    assert train_config("tiny", ())["model"]["d_model"] == train_config("train/tiny", ())["model"]["d_model"] == 32
    own = tmp_path / "mine.yaml"
    own.write_text("extends: vigor\nshard_size: 7\n")
    assert load_config("vigor", str(own))["shard_size"] == 7
    run = _run("prepare", "--dataset", "vigor", "--root", str(tmp_path), "--out", str(tmp_path / "o"),
               "--config", "vigor-fgg2")
    line = _one_error_line(run)
    assert run.returncode == 1 and "no shipped config of that name" in line and "vigor-fg2" in line


def test_an_object_store_without_credentials_is_one_line_not_a_traceback(tmp_path):
    env = {k: v for k, v in __import__("os").environ.items() if not k.startswith("AWS_")}
    env.update(AWS_EC2_METADATA_DISABLED="true", AWS_SHARED_CREDENTIALS_FILE=str(tmp_path / "none"),
               AWS_CONFIG_FILE=str(tmp_path / "none"))
    run = _run("prepare", "--dataset", "vigor", "--root", "s3://no-such-bucket/vigor", "--out", str(tmp_path / "o"),
               env=env)
    assert run.returncode == 1 and "needs credentials" in _one_error_line(run) and "AWS_PROFILE" in run.stderr


def test_config_show_lists_every_key_with_its_meaning():
    import yaml

    run = _run("config", "show", "vigor")
    assert run.returncode == 0 and "fill: pad" in run.stdout and "mosaic (VIGOR: the neighbouring tiles" in run.stdout
    tiny = _run("config", "show", "tiny").stdout
    assert "# ---- tiny.yaml" in tiny and "# ---- vigor.yaml" in tiny and "token_input: projected" in tiny
    resolved = yaml.safe_load(_run("config", "show", "vigor-fg2", "--resolved").stdout)
    assert resolved["sat"]["fit"] == "tile" and resolved["sat"]["gsd"] == 0.12 and "extends" not in resolved
    unknown = _run("config", "show", "nope")
    assert unknown.returncode == 1 and "shipped:" in _one_error_line(unknown)
