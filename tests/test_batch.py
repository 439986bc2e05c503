"""cranio batch (issue #17): --jobs worker processes, --ray on a local Ray, the results table, resume.

The folders are copies of the fixture photos plus a photo without a face and a file that is not an
image. Runs that are killed or interrupted go through a subprocess, as a user's would.
"""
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

from cranio import cli
from cranio.batch import JOURNAL, TABLE_JSONL, TABLE_PARQUET, expand_inputs, input_key

pa = pytest.importorskip("pyarrow", reason="cranio batch needs pyarrow: pip install 'cranio[batch]'")
import pyarrow.parquet as pq  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PHOTOS = [ROOT / "tests/fixtures/photos/astronaut.png", ROOT / "tests/fixtures/photos/camera.png",
          ROOT / "sdk/cranio/samples/astronaut_640x480.jpg"]


def make_folder(d: Path, copies: int) -> Path:
    """``copies`` of each fixture photo, one grey picture without a face, one file that is not an image."""
    import cv2
    d.mkdir(parents=True)
    for i in range(copies):
        for p in PHOTOS:
            shutil.copyfile(p, d / f"{p.stem}_{i:02d}{p.suffix}")
    cv2.imwrite(str(d / "grey.png"), np.full((240, 320, 3), 128, np.uint8))
    (d / "broken.jpg").write_bytes(b"this is not a JPEG")
    return d


def table(out: Path):
    rows = pq.read_table(out / TABLE_PARQUET).to_pylist()
    lines = [json.loads(l) for l in (out / TABLE_JSONL).read_text().splitlines()]
    assert [r["path"] for r in rows] == [r["path"] for r in lines]
    assert len({r["path"] for r in rows}) == len(rows), "a row is duplicated"
    return rows


def journal_rows(out: Path):
    p = out / JOURNAL
    if not p.exists():
        return []
    rows = []
    for line in p.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            pass
    return rows


def _default_sigint() -> None:
    # A suite started in the background (`nohup bash .ci/run &`) inherits SIGINT ignored, and Python then
    # installs no KeyboardInterrupt handler: the child gets the disposition a terminal's Ctrl-C meets.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_cli(*args: str, env=None, **kw) -> subprocess.Popen:
    e = dict(os.environ, **(env or {}))
    return subprocess.Popen([sys.executable, "-m", "cranio", "batch", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=e, preexec_fn=_default_sigint, **kw)


def wait_rows(out: Path, n: int, proc: subprocess.Popen, timeout: float = 120) -> list:
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        rows = [r for r in journal_rows(out) if r["status"] == "ok"]
        if len(rows) >= n:
            return rows
        assert proc.poll() is None, f"the run ended early: {proc.communicate()}"
        time.sleep(0.05)
    raise AssertionError("no rows arrived")


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return make_folder(tmp_path_factory.mktemp("batch") / "photos", 2)


def test_jobs_table_rerun_and_truncated_output(small, tmp_path, capsys):
    out = tmp_path / "out"
    rc = cli.main(["batch", str(small), "-o", str(out), "--jobs", "2", "-q"])
    assert rc == cli.EXIT_UNREADABLE  # broken.jpg; it takes precedence over the grey photo (3)
    rows = table(out)
    by_name = {Path(r["path"]).name: r for r in rows}
    assert len(rows) == 3 * 2 + 2 and set(by_name) == {p.name for p in small.iterdir()}
    assert by_name["broken.jpg"]["status"] == "unreadable" and "not an image" in by_name["broken.jpg"]["message"]
    assert by_name["grey.png"]["status"] == "no-face" and by_name["grey.png"]["faces"] == 0
    assert "broken.jpg" in capsys.readouterr().err  # problems are said even with -q
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 6 and {r["worker"] for r in ok} and all(r["seconds"] > 0 and r["cpu_seconds"] > 0 for r in ok)
    from cranio.result_json import validate_result
    for r in ok:
        assert r["faces"] == 1 and len(r["skull_coeffs"][0]) == 50 and len(r["face_params"][0]["rotation"]) == 3
        doc = json.loads((out / f"{r['name']}.json").read_text())
        validate_result(doc)
        assert r["skull_sd_mm"] == [doc["faces"][0]["skull_sd_mm"]] and r["skull_sd_mm"][0] > 0
        np.testing.assert_array_equal(np.float32(r["skull_coeffs"][0]), np.float32(doc["faces"][0]["skull_coeffs"]))
        assert {o["file"] for o in r["outputs"]} == {f"{r['name']}.json", f"{r['name']}.skull.obj"}
    # the same numbers as the API on the same photo
    import cranio
    face = cranio.Predictor.from_bundle().predict(small / "camera_00.png")[0]
    np.testing.assert_array_equal(np.float32(by_name["camera_00.png"]["skull_coeffs"][0]), face.skull_coeffs)

    # a rerun skips everything done (the unreadable file is tried again), and adds no row
    before = {r["path"]: r["finished_at"] for r in rows}
    assert cli.main(["batch", str(small), "-o", str(out), "--jobs", "2", "-q"]) == cli.EXIT_UNREADABLE
    again = table(out)
    assert len(again) == len(rows) and len(journal_rows(out)) == len(rows)
    redone = {Path(r["path"]).name for r in again if r["finished_at"] != before[r["path"]]}
    assert redone == {"broken.jpg"}

    # a truncated mesh and a missing JSON are redone; a mesh that only exists is not trusted
    mesh = out / f"{by_name['astronaut_01.png']['name']}.skull.obj"
    size = mesh.stat().st_size
    with open(mesh, "r+b") as fh:
        fh.truncate(size // 2)
    (out / f"{by_name['camera_01.png']['name']}.json").unlink()
    with open(out / JOURNAL, "a") as fh:  # a row cut short by a killed driver
        fh.write('{"path": "' + by_name["grey.png"]["path"] + '", "status": "o')
    before = {r["path"]: r["finished_at"] for r in again}
    assert cli.main(["batch", str(small), "-o", str(out), "--jobs", "1", "-q"]) == cli.EXIT_UNREADABLE
    third = table(out)
    redone = {Path(r["path"]).name for r in third if r["finished_at"] != before[r["path"]]}
    assert redone == {"broken.jpg", "astronaut_01.png", "camera_01.png"}
    assert mesh.stat().st_size == size and (out / f"{by_name['camera_01.png']['name']}.json").is_file()
    assert len(third) == len(rows) and len(journal_rows(out)) == len(rows)
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


def test_killed_worker_then_interrupted_run_then_resume(tmp_path):
    # enough inputs that the Ctrl-C after 6 rows lands mid-run on an idle machine too (~30 photos/s)
    copies = 60
    total = 3 * copies + 2
    photos = make_folder(tmp_path / "photos", copies)
    out = tmp_path / "out"
    proc = run_cli(str(photos), "-o", str(out), "--jobs", "2", "-q")
    first = wait_rows(out, 2, proc)
    victim = int(first[-1]["worker"].rsplit(":", 1)[1])
    os.kill(victim, signal.SIGKILL)  # a worker dies: its input is retried in a fresh worker
    wait_rows(out, 6, proc)
    proc.send_signal(signal.SIGINT)  # then Ctrl-C: the table keeps what is done
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    part = table(out)
    assert 6 <= len(part) < total, "the run should have been cut short"
    assert all(r["status"] in ("ok", "no-face", "unreadable") for r in part)  # the killed worker's input retried
    done_before = {r["path"]: r["finished_at"] for r in part if r["status"] in ("ok", "no-face")}

    proc = run_cli(str(photos), "-o", str(out), "--jobs", "2")
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == cli.EXIT_UNREADABLE, err
    assert f"{len(done_before)} of {total} inputs already done" in err
    full = table(out)
    assert len(full) == total and len(journal_rows(out)) == total
    assert sum(r["status"] == "ok" for r in full) == total - 2
    for r in full:  # what was done is kept, not redone
        if r["path"] in done_before:
            assert r["finished_at"] == done_before[r["path"]]
    names = [r["name"] for r in full]
    assert len(set(names)) == len(names)


@pytest.mark.slow
def test_ray_local_killed_actor_then_resume(small, tmp_path):
    pytest.importorskip("ray", reason="the Ray tests need ray: pip install 'cranio[ray]'")
    photos = make_folder(tmp_path / "photos", 4)  # 14 inputs
    out = tmp_path / "out"
    proc = run_cli(str(photos), "-o", str(out), "--ray", "-q")
    first = wait_rows(out, 1, proc, timeout=180)
    os.kill(int(first[0]["worker"].rsplit(":", 1)[1]), signal.SIGKILL)  # Ray restarts it and retries its batch
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == cli.EXIT_UNREADABLE, err
    assert "Traceback" not in err
    rows = table(out)
    assert len(rows) == 14 and sum(r["status"] == "ok" for r in rows) == 12
    assert len({r["worker"] for r in rows if r["status"] == "ok"}) >= 2
    # resume (here with local processes: the rows are the same kind) redoes nothing but the unreadable file
    before = {r["path"]: r["finished_at"] for r in rows}
    assert cli.main(["batch", str(photos), "-o", str(out), "--jobs", "1", "-q"]) == cli.EXIT_UNREADABLE
    again = table(out)
    assert {Path(r["path"]).name for r in again if r["finished_at"] != before[r["path"]]} == {"broken.jpg"}
    assert len(journal_rows(out)) == 14


def test_input_lists_and_globs(small, tmp_path):
    jpgs = sorted(str(p) for p in small.glob("*.jpg"))
    (tmp_path / "list.txt").write_text("# photos\n" + "\n".join(os.path.relpath(p, tmp_path) for p in jpgs) + "\n\n")
    (tmp_path / "list.csv").write_text("id,path\n" + "".join(f"{i},{p}\n" for i, p in enumerate(jpgs)))
    pq.write_table(pa.table({"path": jpgs}), tmp_path / "list.parquet")
    for lst in ("list.txt", "list.csv", "list.parquet"):
        items = expand_inputs([str(tmp_path / lst)])
        assert [str(it[1].resolve()) for it in items] == jpgs, lst
    items = expand_inputs([str(small / "*.jpg"), str(tmp_path / "nothing-*.png")])
    assert [str(it[1]) for it in items if it[0] == "file"] == jpgs
    assert items[-1][0] == "bad" and "no file matches" in items[-1][2]
    # the same file named twice is one input
    assert len(expand_inputs([jpgs[0], str(tmp_path / "list.txt")])) == len(jpgs)
    assert input_key(Path(jpgs[0])) == input_key(Path(os.path.relpath(jpgs[0])))


def test_refusals(small, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / TABLE_JSONL).write_text("my own notes\n")  # never overwritten
    assert cli.main(["batch", str(small / "grey.png"), "-o", str(out), "-q"]) == cli.EXIT_USAGE
    assert "refusing to overwrite" in capsys.readouterr().err
    assert (out / TABLE_JSONL).read_text() == "my own notes\n"
    assert cli.main(["batch", str(small), "-o", str(tmp_path / "o2"), "--workers", "2"]) == cli.EXIT_USAGE
    assert "--workers is for --ray" in capsys.readouterr().err
    # a missing extra: one line naming the pip command
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    assert cli.main(["batch", str(small), "-o", str(tmp_path / "o2"), "-q"]) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert 'pip install "cranio[batch]"' in err and "Traceback" not in err


def test_one_batch_per_output_folder(small, tmp_path, capsys):
    fcntl = pytest.importorskip("fcntl")
    out = tmp_path / "out"
    out.mkdir()
    with open(out / ".cranio-batch.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        assert cli.main(["batch", str(small / "grey.png"), "-o", str(out), "-q"]) == cli.EXIT_USAGE
    assert "another cranio batch" in capsys.readouterr().err


def test_predict_and_import_do_not_load_the_extras(tmp_path):
    code = ("import sys; from cranio.cli import main; "
            f"rc = main(['predict', {str(PHOTOS[1])!r}, '-o', {str(tmp_path)!r}, '-q']); "
            "bad = [m for m in ('ray', 'pyarrow', 'tqdm', 'pandas') if m in sys.modules]; "
            "assert rc == 0 and not bad, (rc, bad)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    # --jobs works where ray cannot be imported at all
    code = ("import sys; sys.modules['ray'] = None; from cranio.cli import main; "
            f"rc = main(['batch', {str(PHOTOS[1])!r}, '-o', {str(tmp_path / 'b')!r}, '--jobs', '1', '-q']); "
            "assert rc == 0, rc")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "b" / "camera.skull.obj").is_file() and (tmp_path / "b" / TABLE_PARQUET).is_file()


def test_ray_address_that_does_not_answer(small, tmp_path, capsys):
    pytest.importorskip("ray", reason="the Ray tests need ray: pip install 'cranio[ray]'")
    t = time.monotonic()
    assert cli.main(["batch", str(small / "grey.png"), "-o", str(tmp_path), "--ray", "127.0.0.1:1"]) == cli.EXIT_USAGE
    assert "--ray 127.0.0.1:1: cannot connect" in capsys.readouterr().err
    assert time.monotonic() - t < 30  # ray.init alone retries for minutes
    assert not (tmp_path / JOURNAL).exists()


@pytest.mark.skipif(sys.platform in ("darwin", "win32"), reason="needs a file system that takes any bytes as a name")
def test_file_name_that_is_not_utf8(tmp_path):
    d = tmp_path / "photos"
    d.mkdir()
    raw = os.path.join(os.fsencode(d), b"caf\xe9.png")
    shutil.copyfile(PHOTOS[1], raw)
    out = tmp_path / "out"
    assert cli.main(["batch", str(d), "-o", str(out), "--jobs", "1", "-q"]) == cli.EXIT_OK
    (row,) = table(out)
    assert row["status"] == "ok" and row["path"].endswith("caf\ufffd.png") and row["name"] == "caf\ufffd"
    assert (out / "caf\ufffd.skull.obj").is_file()
    assert cli.main(["batch", str(d), "-o", str(out), "--jobs", "1", "-q"]) == cli.EXIT_OK
    assert table(out)[0]["finished_at"] == row["finished_at"]  # found done again
