"""Every CLI and start-up error is one line on stderr and exit code 2, never a traceback.

The real ``omniball`` script runs as a subprocess on bad inputs (files, numbers, ids, ports,
devices, settings); each case asserts exactly one stderr line that names the input and the
rule. The cases run a few at a time in one module fixture (a CLI start costs about a second).
Port 0 is checked on a real server: both chosen ports are printed and answer.
"""

from __future__ import annotations

import os
import signal
import socket
import sqlite3
import subprocess
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from omniball.server.storage import LATEST_VERSION, StorageError, open_database

OMNIBALL = str(Path(sys.executable).parent / "omniball")
LAYOUT = str(Path(__file__).resolve().parent.parent / "examples" / "camera_layout.json")
#: A refusal takes a CLI start (a second or two, more on a loaded machine); a run goes on.
TIMEOUT_S = 60.0
WAYPOINTS = '{"waypoints": [{"x_m": 0, "y_m": 0, "heading_deg": 0}, {"x_m": 1, "y_m": 0, "heading_deg": 0}]}'


@dataclass(frozen=True)
class Case:
    name: str
    argv: tuple[str, ...]
    #: Fragments the one stderr line must contain: the input's name and the rule.
    expect: tuple[str, ...]
    env: tuple[tuple[str, str], ...] = ()
    busy_port: str | None = None  # "http", "viser" or "foxglove": a listener holds the port given


def _serve(*extra: str) -> tuple[str, ...]:
    return ("serve", "--no-viser", "--http-port", "0", *extra)


CASES = [
    # omniball serve: a wrong --db
    Case(
        "serve-db-random-bytes", _serve("--db", "random.db"), ("db = 'random.db'", "not an SQLite database")
    ),
    Case("serve-db-truncated", _serve("--db", "truncated.db"), ("db = 'truncated.db'", "truncated")),
    Case("serve-db-wrong-schema", _serve("--db", "wrong.db"), ("db = 'wrong.db'", "wrong schema", "missing")),
    Case("serve-db-newer-schema", _serve("--db", "newer.db"), ("db = 'newer.db'", "newer than this code")),
    Case("serve-db-foreign", _serve("--db", "foreign.db"), ("db = 'foreign.db'", "not an omniball database")),
    Case("serve-db-read-only", _serve("--db", "ro.db"), ("db = 'ro.db'", "read-only")),
    Case("serve-db-directory", _serve("--db", "adir"), ("db = 'adir'", "is a directory")),
    # omniball serve: other settings and files
    Case(
        "serve-token-unwritable",
        _serve("--db", "t.db", "--host", "0.0.0.0"),
        ("token_file = ", "afile", "is not a folder"),
        env=(("OMNIBALL_TOKEN_FILE", "afile/token"),),
    ),
    Case(
        "serve-bad-device",
        _serve("--db", "d.db", "--robot", "serial", "--device", "no-such-tty"),
        ("device = 'no-such-tty'", "cannot open"),
    ),
    Case(
        "serve-truth-binary",
        _serve("--db", "t.db", "--truth", "random.db"),
        ("--truth = 'random.db'", "not UTF-8"),
    ),
    Case(
        "serve-geometry-bad",
        _serve("--db", "g.db", "--geometry", "nope"),
        ("geometry = 'nope'", "must be one of"),
    ),
    Case(
        "serve-config-binary",
        _serve("--db", "c.db", "--config", "random.db"),
        ("config = 'random.db'", "not UTF-8"),
    ),
    Case(
        "serve-http-port-busy",
        ("serve", "--no-viser", "--db", "h.db"),
        ("http_port = ", "already in use"),
        busy_port="http",
    ),
    Case(
        "serve-viser-port-busy",
        ("serve", "--db", "v.db"),
        ("viser_port = ", "already in use"),
        busy_port="viser",
    ),
    Case(
        "serve-foxglove-port-busy",
        ("serve", "--no-viser", "--http-port", "0", "--db", "f.db"),
        ("foxglove_port = ", "already in use"),
        busy_port="foxglove",
    ),
    Case(
        "serve-foxglove-port-range",
        _serve("--db", "fr.db", "--foxglove-port", "70000"),
        ("foxglove_port = 70000", "TCP port"),
    ),
    # omniball plan: input caps
    Case("plan-dev-zero", ("plan", "/dev/zero"), ("waypoints = '/dev/zero'", "larger than 16 MiB")),
    Case(
        "plan-deep-nesting",
        ("plan", "deep.json"),
        ("waypoints = 'deep.json'", "nested deeper than 64 levels"),
    ),
    # omniball runs: ids
    Case("runs-show-0", ("runs", "--db", "good.db", "show", "0"), ("argument id", "'0'", "[1, 2**63 - 1]")),
    Case(
        "runs-show-negative",
        ("runs", "--db", "good.db", "show", "-1"),
        ("argument id", "'-1'", "[1, 2**63 - 1]"),
    ),
    Case(
        "runs-show-2^63", ("runs", "--db", "good.db", "show", str(2**63)), ("argument id", "[1, 2**63 - 1]")
    ),
    Case("runs-show-missing", ("runs", "--db", "good.db", "show", "77"), ("run id = 77", "no such run")),
    Case(
        "runs-export-2^63",
        ("runs", "--db", "good.db", "export", str(2**63)),
        ("argument id", "[1, 2**63 - 1]"),
    ),
    Case(
        "runs-list-foreign-db",
        ("runs", "--db", "foreign.db", "list"),
        ("--db = 'foreign.db'", "not an omniball"),
    ),
    # the other commands
    Case("simulate-binary", ("simulate", "random.db"), ("waypoints = 'random.db'", "not UTF-8")),
    Case(
        "experiment-path-2^63",
        ("experiment", f"path:{2**63}", "--db", "e.db", "--repeat", "1"),
        ("experiment = 'path:", "[1, 2**63 - 1]"),
    ),
    Case(
        "calibrate-db-random",
        ("calibrate", "--db", "random.db"),
        ("--db = 'random.db'", "not an SQLite database"),
    ),
    Case(
        "camera-layout-deep",
        ("camera", "markers", "--layout", "deep.json", "--out", "m"),
        ("--layout = 'deep.json'", "deeper"),
    ),
    Case(
        "sim-firmware-link-folder",
        ("sim-firmware", "--link", "afile/pty"),
        ("--link = 'afile/pty'", "not an existing folder"),
    ),
]


def _make_read_only(path: Path) -> Callable[[], None] | None:
    """Make ``path`` unwritable even for root (immutable) or, unprivileged, mode 0444.
    Returns the undo, or None when this machine cannot do it."""
    if os.geteuid() != 0:
        path.chmod(0o444)
        return lambda: path.chmod(0o644)
    if subprocess.run(["chattr", "+i", str(path)], capture_output=True).returncode != 0:
        return None
    return lambda: subprocess.run(["chattr", "-i", str(path)], check=True)


def _fixtures(d: Path) -> None:
    (d / "random.db").write_bytes(os.urandom(64 * 1024))
    open_database(d / "good.db").close()
    good = (d / "good.db").read_bytes()
    (d / "truncated.db").write_bytes(good[: len(good) // 2])
    (d / "ro.db").write_bytes(good)
    with sqlite3.connect(d / "wrong.db") as c:  # says it is our latest version but is not
        c.execute("CREATE TABLE runs (a)")
        c.execute(f"PRAGMA user_version = {LATEST_VERSION}")
    with sqlite3.connect(d / "newer.db") as c:
        c.execute("CREATE TABLE x (a)")
        c.execute(f"PRAGMA user_version = {LATEST_VERSION + 1}")
    with sqlite3.connect(d / "foreign.db") as c:  # another application's file
        c.execute("CREATE TABLE customers (id INTEGER PRIMARY KEY, name TEXT)")
        c.execute("INSERT INTO customers (name) VALUES ('ada')")
    (d / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    (d / "wp.json").write_text(WAYPOINTS)
    (d / "afile").write_text("a regular file, not a folder")
    (d / "adir").mkdir()


@dataclass(frozen=True)
class Result:
    returncode: int | None  # None: still running after TIMEOUT_S (killed)
    stderr: str


def _run(case: Case, d: Path) -> Result:
    env = dict(os.environ, **dict(case.env))
    env.pop("OMNIBALL_CONFIG", None)
    argv = list(case.argv)
    holder = None
    if case.busy_port is not None:
        holder = socket.socket()
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = str(holder.getsockname()[1])
        argv += {
            "http": ["--http-port", port],
            "viser": ["--http-port", "0", "--viser-port", port],
            "foxglove": ["--foxglove-port", port],
        }[case.busy_port]
    try:
        proc = subprocess.Popen(
            [OMNIBALL, *argv],
            cwd=d,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            _out, err = proc.communicate(timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:  # it did not refuse the input: it ran on
            proc.send_signal(signal.SIGINT)  # a console stops its children on Ctrl-C
            try:
                _out, err = proc.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                _out, err = proc.communicate()
            return Result(None, err)
        return Result(proc.returncode, err)
    finally:
        if holder is not None:
            holder.close()


@pytest.fixture(scope="module")
def results(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[dict[str, Result | None]]:
    d = tmp_path_factory.mktemp("cli-errors")
    _fixtures(d)
    undo = _make_read_only(d / "ro.db")
    try:
        cases = [c for c in CASES if undo is not None or c.name != "serve-db-read-only"]
        with ThreadPoolExecutor(max_workers=3) as pool:
            done = dict(zip([c.name for c in cases], pool.map(lambda c: _run(c, d), cases), strict=True))
        out: dict[str, Result | None] = {c.name: None for c in CASES}
        out.update(done)
        yield out
    finally:
        if undo is not None:
            undo()


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_one_line_exit_2(case: Case, results: dict[str, Result | None]) -> None:
    r = results[case.name]
    if r is None:
        pytest.skip("cannot make a file read-only on this machine (root without chattr)")
    assert r.returncode is not None, f"{case.name}: still running after {TIMEOUT_S} s:\n{r.stderr[-2000:]}"
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, f"{case.name}: {len(lines)} stderr lines:\n{r.stderr[-3000:]}"
    assert r.returncode == 2, f"{case.name}: exit {r.returncode}: {lines}"
    line = lines[0]
    assert line.startswith("error: ") and "Traceback" not in r.stderr
    for fragment in case.expect:
        assert fragment in line, f"{case.name}: {fragment!r} not in {line!r}"


def test_port_0_chooses_both_ports_and_prints_them(tmp_path: Path) -> None:
    """``--http-port 0 --viser-port 0``: the console binds free ports and prints them; both answer."""
    proc = subprocess.Popen(
        [OMNIBALL, "serve", "--db", str(tmp_path / "p.db"), "--http-port", "0", "--viser-port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        printed: dict[str, str] = {}
        for line in proc.stdout:
            key, _, url = line.partition(":")
            printed[key.strip()] = url.strip()
            if key.startswith("API docs"):
                break
        page_url, docs_url = printed["omniball console"], printed["API docs"]
        http_port = int(docs_url.rsplit(":", 1)[1].split("/")[0])
        viser_port = int(page_url.rsplit(":", 1)[1].rstrip("/"))
        assert 0 not in (http_port, viser_port) and http_port != viser_port
        assert httpx.get(f"http://127.0.0.1:{http_port}/api/status", timeout=10).status_code == 200
        assert httpx.get(page_url, timeout=10).status_code == 200
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ----- in-process: the caps and the database checks, with what must stay accepted


def test_json_depth_cap_is_exact(tmp_path: Path) -> None:
    from omniball.drivers.json_file import MAX_JSON_DEPTH, InputFileError, load_json_file

    assert MAX_JSON_DEPTH == 64  # as the CLI cases expect
    ok, deep = tmp_path / "ok.json", tmp_path / "deep.json"
    ok.write_text("[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH)
    deep.write_text('{"a": ' * (MAX_JSON_DEPTH + 1) + "1" + "}" * (MAX_JSON_DEPTH + 1))
    nested: list[object] = []
    for _ in range(MAX_JSON_DEPTH - 1):
        nested = [nested]
    assert load_json_file(ok, "x") == nested
    with pytest.raises(InputFileError, match=f"x = .*deep.json.*nested deeper than {MAX_JSON_DEPTH} levels"):
        load_json_file(deep, "x")


def test_foreign_database_is_left_byte_for_byte(tmp_path: Path) -> None:
    """Refusing another application's SQLite file writes nothing to it (no WAL switch, no tables)."""
    from omniball.server.storage.fileformat import BadDatabaseFile

    path = tmp_path / "theirs.db"
    with sqlite3.connect(path) as c:
        c.execute("CREATE TABLE notes (t TEXT)")
        c.execute("INSERT INTO notes VALUES ('keep me')")
    before = path.read_bytes()
    with pytest.raises(BadDatabaseFile, match="not an omniball database"):
        open_database(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["theirs.db"]


def test_good_and_empty_databases_still_open(tmp_path: Path) -> None:
    empty = tmp_path / "empty.db"
    empty.touch()
    for path in (tmp_path / "new.db", empty, tmp_path / "new.db"):  # created, empty, reopened
        open_database(path).close()
    with pytest.raises(StorageError, match="cannot open: its folder"):
        open_database(tmp_path / "missing-folder" / "x.db")


def test_truncation_is_left_to_sqlite_when_a_wal_is_pending(tmp_path: Path) -> None:
    """A non-empty WAL may hold the pages a crashed checkpoint had not copied yet."""
    from omniball.server.storage.fileformat import BadDatabaseFile, check_file

    good = tmp_path / "good.db"
    open_database(good).close()
    cut = tmp_path / "cut.db"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(BadDatabaseFile, match="truncated"):
        check_file(cut)
    (tmp_path / "cut.db-wal").write_bytes(b"\0" * 32)
    check_file(cut)  # not refused here: SQLite recovers or refuses it
