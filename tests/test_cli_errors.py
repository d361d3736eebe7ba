"""The program's user errors (issue 7): one line on stderr and exit code 2, a traceback only with --debug."""

from __future__ import annotations

from _cases import cli, write


def test_program_prints_one_line_and_exit_code_and_traceback_only_with_debug(tmp_path, env):
    bad = write(tmp_path / "bad.toml", "[heartbeat]\nmax_cycles = 0\n")
    r = cli("check", bad, env=env)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"error: {bad}: heartbeat.max_cycles: Input should be greater than or equal to 1 (got 0)"
    ]
    assert "Traceback" not in r.stderr
    r = cli("--debug", "check", bad, env=env)
    assert r.returncode == 2 and "Traceback" in r.stderr and "ConfigError" in r.stderr
    r = cli("run", tmp_path / "missing.toml", env=env)
    assert r.returncode == 2 and r.stderr.strip() == f"error: case file not found: {tmp_path / 'missing.toml'}"
    r = cli("run", bad, "--out", "/proc/heartpatch-not-writable", env=env)  # validation first: still the config
    assert r.returncode == 2 and "heartbeat.max_cycles" in r.stderr
