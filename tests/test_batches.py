"""Batches as users run them (issue 27): names the results file must escape, provenance of a resumed log,
which failures are retried, and interrupts that end every process of the run."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from inloc.batch import run_batch
from inloc.cli import main
from inloc.config import Config
from inloc.datasets.inloc_layout import read_inloc_layout
from inloc.datasets.model import Query
from inloc.datasets.results import decode_name, encode_name, read_results, write_results
from inloc.errors import InLocError
from inloc.geometry import Camera, Pose
from inloc.results import LocalizationResult
from inloc.runlog import RETRY, TASK_FAILED, read_log, read_log_header

CAM = Camera(500.0, 500.0, 320.0, 240.0, 640, 480)
FAST = ["--set", "retrieval.top_k=8", "--set", "homography.rerank_top=3"]


def _pose(x: float) -> Pose:
    return Pose(np.eye(3), np.array([x, 0.0, 0.0]))


def _queries(d: Path, names: list[str]) -> list[Query]:
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for n in names:
        (d / n).write_bytes(b"image " + n.encode("utf-8", "surrogateescape"))
        out.append(Query(n, d / n, CAM))
    return out


class Backend:
    """Every query localized at x = its position in ``pose_of`` (default 1.0); records the names it ran."""

    def __init__(self, status: str = "localized", evidence: dict | None = None) -> None:
        self.runs: list[list[str]] = []
        self.status, self.evidence = status, evidence or {}

    def __call__(self, todo):
        self.runs.append([q.name for q in todo])
        for q in todo:
            yield LocalizationResult(
                q.name, self.status, pose=_pose(1.0 + len(self.runs)), db_name="db", evidence=dict(self.evidence)
            )


DB = {"path": "/db", "sha256": "a" * 64}


# ------------------------------------------------------------------------------- 1. names
@pytest.mark.parametrize(
    "name",
    [
        "mein foto.jpg",
        "IMG_0001 (1).jpg",
        "100%.jpg",
        "a%20b.jpg",
        "#1.jpg",
        "tab\there.png",
        "ü ß.jpg",
        "bad\udcffbyte.jpg",
    ],
)
def test_results_file_escapes_names_reversibly(tmp_path, name):
    enc = encode_name(name)
    assert len(enc.split()) == 1 and not enc.startswith("#") and decode_name(enc) == name
    write_results(tmp_path / "r.txt", {name: _pose(1.0), "plain.jpg": _pose(2.0)})
    assert (tmp_path / "r.txt").read_text().splitlines()[1].startswith("plain.jpg ")  # plain names unchanged
    back = read_results(tmp_path / "r.txt")
    assert list(back) == [name, "plain.jpg"] and np.allclose(back[name].t, [1, 0, 0])


def test_a_batch_with_spaces_in_names_finishes_and_evaluates(tmp_path, capsys):
    names = ["mein foto.jpg", "IMG_0001 (1).jpg", "ok.jpg"]
    qs = _queries(tmp_path / "q", names)
    out = tmp_path / "r.txt"
    run_batch(qs, Backend(), Config(), out, progress=False)
    assert "mein%20foto.jpg " in out.read_text() and "IMG_0001%20(1).jpg " in out.read_text()
    assert list(read_results(out)) == names
    # inloc evaluate maps the names back: the reference (unescaped names round-trip) matches every query
    ref = tmp_path / "ref.txt"
    write_results(ref, {n: _pose(2.0) for n in names})
    assert main(["evaluate", "--results", str(out), "--reference", str(ref)]) == 0
    assert "100.0" in capsys.readouterr().out


def test_a_name_no_results_file_can_hold_stops_before_any_query(tmp_path):
    be = Backend()
    qs = _queries(tmp_path / "q", ["a.jpg"]) + [Query("", tmp_path / "q" / "a.jpg", CAM)]
    with pytest.raises(InLocError, match="empty query name"):
        run_batch(qs, be, Config(), tmp_path / "r.txt", progress=False)
    assert be.runs == [] and not (tmp_path / "r.log.jsonl").exists()


# ------------------------------------------------------------------------------- 2. provenance
def test_resuming_with_other_settings_or_database_is_refused(tmp_path):
    qs = _queries(tmp_path / "q", ["a.jpg", "b.jpg"])
    out = tmp_path / "r.txt"
    run_batch(qs, Backend(), Config(), out, progress=False, database=DB)
    head = read_log_header(out.with_suffix(".log.jsonl"))
    assert head["database"] == DB and head["settings"]["retrieval"]["top_k"] == Config().retrieval.top_k
    cfg_before = out.with_suffix(".config.json").read_text()
    be = Backend()
    other = Config().replace(**{"retrieval.top_k": 7})
    with pytest.raises(
        InLocError,
        match=r"this log was made with other settings: retrieval.top_k: log \d+, now 7\. "
        r"Delete r.log.jsonl .* or use another --out",
    ):
        run_batch(qs, be, other, out, progress=False, database=DB)
    floor = Config().replace(**{"retrieval.restrict_to_floor": "f2"})
    with pytest.raises(InLocError, match=r"--floor \(retrieval.restrict_to_floor\): log None, now 'f2'"):
        run_batch(qs, be, floor, out, progress=False, database=DB)
    with pytest.raises(InLocError, match="other settings: the database"):
        run_batch(qs, be, Config(), out, progress=False, database={"path": "/db", "sha256": "b" * 64})
    assert be.runs == [] and out.with_suffix(".config.json").read_text() == cfg_before
    # settings that never change an answer may differ
    run_batch(qs, be, Config().replace(num_threads=1), out, progress=False, database=DB)
    assert be.runs == [[]]


def test_cli_resume_with_another_set_exits_2(tiny_building, tiny_db, tmp_path, capsys):
    q = read_inloc_layout(tiny_building).queries[0]
    d = tmp_path / "q"
    d.mkdir()
    shutil.copy(q.image_path, d / q.image_path.name)
    c = q.camera
    args = [
        "localize",
        str(tiny_db),
        "--queries",
        str(d),
        "--out",
        str(tmp_path / "r.txt"),
        "--intrinsics",
        f"{c.fx},{c.fy},{c.cx},{c.cy}",
        "--workers",
        "1",
    ]
    assert main(args + FAST) in (0, 1)
    log = (tmp_path / "r.log.jsonl").read_text()
    assert main(args + FAST + ["--set", "acceptance.min_inliers=1000"]) == 2
    assert "this log was made with other settings: acceptance.min_inliers" in capsys.readouterr().err
    assert main(args + FAST + ["--floor", "nowhere"]) == 2  # a floor the database lacks: named as such
    assert "unknown floor 'nowhere'" in capsys.readouterr().err
    assert main(args + FAST + ["--floor", "F2"]) == 2  # a real floor, but not the log's setting
    assert "--floor" in capsys.readouterr().err
    assert (tmp_path / "r.log.jsonl").read_text() == log


def test_a_changed_query_image_is_run_again(tmp_path):
    qs = _queries(tmp_path / "q", ["a.jpg", "b.jpg"])
    out = tmp_path / "r.txt"
    be = Backend()
    run_batch(qs, be, Config(), out, progress=False)
    run_batch(qs, be, Config(), out, progress=False)
    assert be.runs == [["a.jpg", "b.jpg"], []]
    (tmp_path / "q" / "b.jpg").write_bytes(b"another photo")
    res = run_batch(qs, be, Config(), out, progress=False)
    assert be.runs[2] == ["b.jpg"]
    assert np.allclose(res[1].pose.t, [4, 0, 0]) and np.allclose(read_results(out)["b.jpg"].t, [4, 0, 0])
    recs = read_log(out.with_suffix(".log.jsonl"), superseded=False)
    assert [r.query for r in recs] == ["a.jpg", "b.jpg"] and np.allclose(recs[1].pose.t, [4, 0, 0])
    assert len(read_log(out.with_suffix(".log.jsonl"))) == 3  # the superseded record is kept


def test_a_log_without_header_is_resumed_with_a_warning(tmp_path):
    qs = _queries(tmp_path / "q", ["a.jpg", "b.jpg"])
    log = tmp_path / "r.log.jsonl"
    log.write_text(json.dumps(LocalizationResult("a.jpg", "rejected", reason="old").to_json()) + "\n")
    be = Backend()
    with pytest.warns(UserWarning, match="older inloc .no settings header"):
        res = run_batch(qs, be, Config().replace(**{"retrieval.top_k": 3}), tmp_path / "r.txt", progress=False)
    assert be.runs == [["b.jpg"]] and res[0].reason == "old"


def test_out_inside_a_database_folder_is_refused(tiny_db, tmp_path):
    db = tmp_path / "db"
    db.mkdir()
    for f in ("config.json", "build.json", "names.json"):
        shutil.copy(tiny_db / f, db / f)
    before = (db / "config.json").read_bytes()
    qs = _queries(tmp_path / "q", ["a.jpg"])
    for out in (db / "config.json", db / "sub" / "r.txt"):
        with pytest.raises(InLocError, match="inside the database folder"):
            run_batch(qs, Backend(), Config(), out, progress=False)
    assert (db / "config.json").read_bytes() == before and not (db / "config.log.jsonl").exists()
    assert (
        main(
            [
                "localize",
                str(tiny_db),
                "--queries",
                str(tmp_path / "q"),
                "--out",
                str(tiny_db / "config.json"),
                "--workers",
                "1",
            ]
        )
        == 2
    )
    assert json.loads((tiny_db / "config.json").read_text()) and not (tiny_db / "config.log.jsonl").exists()


# ------------------------------------------------------------------------------- 3. failure classes
def test_retry_records_run_again_and_the_querys_own_failures_do_not(tmp_path):
    qs = _queries(tmp_path / "q", ["a.jpg", "b.jpg", "c.jpg"])
    out = tmp_path / "r.txt"

    def first(todo):
        yield LocalizationResult("a.jpg", "failed", reason="store", evidence={RETRY: True})
        yield LocalizationResult("b.jpg", "failed", reason="lost", evidence={TASK_FAILED: True})
        yield LocalizationResult("c.jpg", "failed", reason="not an image")

    run_batch(qs, first, Config(), out, progress=False)
    be = Backend()
    res = run_batch(qs, be, Config(), out, progress=False)
    assert be.runs == [["a.jpg", "b.jpg"]] and [r.status for r in res] == ["localized", "localized", "failed"]


def test_localize_classifies_store_failures_as_retry(tiny_building, tiny_db, tmp_path):
    from inloc import Localizer

    q = read_inloc_layout(tiny_building).queries[0]
    loc = Localizer(tiny_db, Config().replace(**{"retrieval.top_k": 4, "homography.rerank_top": 2}))

    def broken(*a, **k):
        raise OSError(5, "Input/output error")

    good = Query(q.name, q.image_path, q.camera)
    loc.store.read_grids = broken
    r = loc.localize(good)
    assert r.status == "failed" and r.evidence.get(RETRY) is True and "Input/output" in r.reason
    (tmp_path / "t.jpg").write_bytes(q.image_path.read_bytes()[:200])
    r = loc.localize(Query("t.jpg", tmp_path / "t.jpg", q.camera))
    assert r.status == "failed" and not r.evidence.get(RETRY)  # its own image: final
    loc.close()


def test_a_truncated_shard_stops_the_batch_before_its_first_query(tiny_building, tiny_db, tmp_path, capsys):
    db = tmp_path / "db"
    shutil.copytree(tiny_db, db, copy_function=os.link)
    shard = sorted((db / "features").glob("shard_*.h5"))[0]
    data = shard.read_bytes()
    shard.unlink()
    shard.write_bytes(data[: len(data) // 2])
    q = read_inloc_layout(tiny_building).queries[0]
    c = q.camera
    rc = main(
        [
            "localize",
            str(db),
            "--queries",
            str(q.image_path),
            "--out",
            str(tmp_path / "r.txt"),
            "--intrinsics",
            f"{c.fx},{c.fy},{c.cx},{c.cy}",
            "--workers",
            "1",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert "database is damaged: feature shard cannot be read" in err and shard.name in err
    assert not (tmp_path / "r.log.jsonl").exists()


def test_kernels_fall_back_when_numba_has_no_writable_cache(tmp_path):
    pytest.importorskip("numba")
    script = tmp_path / "k.py"
    script.write_text(
        "import os\n"
        "import numba.core.caching as c\n"
        "impl = getattr(c, 'CacheImpl', None) or c._CacheImpl\n"
        "impl._locator_classes = [c.UserProvidedCacheLocator]  # no in-tree / user-wide cache\n"
        "from inloc import kernels\n"
        "@kernels.jit\n"
        "def twice(x):\n"
        "    return 2 * x\n"
        "print(twice(21), bool(os.environ.get('NUMBA_CACHE_DIR')))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1] / "src")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["42", "True"]


# ------------------------------------------------------------------------------- 4. interrupts
def _session(sid: int) -> list[int]:
    out = []
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                if os.getsid(int(p)) == sid:
                    with open(f"/proc/{p}/stat") as fh:
                        if fh.read().rsplit(")", 1)[1].split()[0] != "Z":
                            out.append(int(p))
            except (OSError, IndexError):
                pass
    return out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_sigterm_ends_every_process_of_the_run(tiny_building, tiny_db, tmp_path, sig):
    """SIGTERM: the run ends its workers and exits 143; SIGKILL (no clean-up possible): the workers notice
    their parent is gone and end themselves, and the resource tracker with them."""
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    env.pop("INLOC_TEST_NO_SUBPROCESS", None)
    out = tmp_path / "r.txt"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "inloc.cli",
            "localize",
            str(tiny_db),
            "--queries",
            str(tiny_building),
            "--out",
            str(out),
        ],  # default --workers
        env=env,
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120 and p.poll() is None:
            kids = [k for k in _session(p.pid) if k != p.pid]
            cmd = [open(f"/proc/{k}/cmdline", "rb").read() for k in kids if os.path.exists(f"/proc/{k}/cmdline")]
            if any(b"spawn_main" in c for c in cmd):
                break
            time.sleep(0.2)
        else:
            pytest.fail(f"no worker process started (rc {p.poll()}): {p.stderr.read().decode()[-2000:]}")
        time.sleep(1.0)  # the worker is starting (building its Localizer)
        assert p.poll() is None
        p.send_signal(sig)
        rc = p.wait(60)
        err = p.stderr.read().decode()
        if sig == signal.SIGTERM:
            assert rc == 143 and "terminated" in err, err[-2000:]
        t0 = time.monotonic()
        while _session(p.pid) and time.monotonic() - t0 < 15:
            time.sleep(0.2)
        assert _session(p.pid) == [], "processes of the run left behind"
    finally:
        for k in _session(p.pid):
            os.kill(k, signal.SIGKILL)
        if p.poll() is None:
            p.kill()
