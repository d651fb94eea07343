"""Tests for `vacgrasp_jax.data.dataset`: deterministic shards, crash-safe resume, checksums, streaming."""

from __future__ import annotations

import hashlib
import io
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from vacgrasp_jax.data import dataset
from vacgrasp_jax.data.dataset import DatasetError, DatasetWarning, DatasetWriter, open_dataset

CONFIG = {"seed": 3, "grasps": {"count": 60, "unit_size": 10}, "scene": {"scale": [0.8, 1.2]}}
METADATA = {"objects": ["cube", "can", "bottle"]}
# Units 0..5; units 4 and 5 are the test split (object-wise: the split belongs to the unit).
PLAN = [(unit, "test" if unit >= 4 else "train", 7 + unit) for unit in range(6)]


def make_records(unit: int, n: int) -> dict[str, np.ndarray]:
    """Deterministic records of one unit; q spans [0, 1] so some fall at or below q_min = 0.3."""
    rng = np.random.default_rng(1000 + unit)
    records = dataset.empty_records(n)
    records["patch"][:] = rng.normal(size=records["patch"].shape)
    records["q"][:] = rng.random(n)
    records["q"][:2] = [0.3, 0.2]  # exactly q_min is discarded
    records["feasible"][:] = records["q"] > 0.5
    records["pressure"][:] = rng.random(n)
    records["object_id"][:] = unit % 3
    records["scale"][:] = 1.0
    records["object_pose"][:] = np.eye(4)
    records["camera_pose"][:] = np.eye(4)
    records["center"][:] = rng.normal(size=(n, 3))
    records["approach"][:] = [0.0, 0.0, 1.0]
    records["roll"][:] = rng.random(n)
    records["seed"][:] = 10_000 + unit
    records["index"][:] = np.arange(n)
    return records


def write_plan(path: Path, units=PLAN, **kwargs) -> dict[str, int]:
    with DatasetWriter(path, CONFIG, metadata=METADATA, flush_seconds=0, **kwargs) as writer:
        for unit, split, n in units:
            if unit not in writer.done_units():
                writer.write_unit(unit, split, make_records(unit, n))
        return writer.finish(expected_units=[u for u, _, _ in PLAN])


def folder_bytes(path: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The dataset of an uninterrupted run."""
    path = tmp_path_factory.mktemp("reference") / "ds"
    write_plan(path)
    return path


# --- schema and shard bytes --------------------------------------------------------------------


def test_schema_table():
    assert [s.name for s in dataset.SCHEMA] == [
        "patch", "q", "feasible", "pressure", "object_id", "scale", "object_pose",
        "camera_pose", "center", "approach", "roll", "seed", "index",
    ]  # fmt: skip
    assert dataset.RECORD_BYTES == 3 * 24 * 24 * 4 + 6 * 4 + 1 + 8 + 2 * 64 + 2 * 12 == 7097
    records = dataset.empty_records(5)
    for spec in dataset.SCHEMA:
        assert records[spec.name].dtype == np.dtype(spec.dtype)
        assert records[spec.name].shape == (5, *spec.shape)


def test_shard_bytes_are_deterministic(monkeypatch):
    records = make_records(0, 12)
    first = dataset.encode_shard(records)
    # A later clock (np.savez would stamp it into the zip) and copies of the arrays change nothing.
    monkeypatch.setattr(time, "time", lambda: 2_000_000_000.0)
    second = dataset.encode_shard({k: v.copy() for k, v in records.items()})
    assert first == second
    # float64 / int64 inputs are cast to the schema dtypes and give the same bytes.
    wide = {k: (v.astype(np.float64) if v.dtype == np.float32 else v) for k, v in records.items()}
    wide["object_id"] = records["object_id"].astype(np.int64)
    assert dataset.encode_shard(wide) == first
    # It is an ordinary .npz.
    with np.load(io.BytesIO(first)) as loaded:
        for name, value in records.items():
            np.testing.assert_array_equal(loaded[name], value)
    decoded = dataset.decode_shard(first)
    assert list(decoded) == [s.name for s in dataset.SCHEMA]


def test_shard_format_is_stable():
    """The bytes of a fixed shard: a change here breaks "same seed ⇒ same bytes" across versions."""
    records = dataset.empty_records(2)
    records["q"][:] = [0.25, 0.75]
    records["index"][:] = [0, 1]
    records["seed"][:] = 2**63 + 1
    data = dataset.encode_shard(records)
    assert len(data) == dataset.shard_overhead_bytes() + 2 * dataset.RECORD_BYTES
    assert hashlib.sha256(data).hexdigest() == (
        "f1002a304e8455be7f5ee5d6dab362762f8c32f5eec5f88329d7104006811d6e"
    )


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r.pop("roll"), "missing field"),
        (lambda r: r.update(rol=r["roll"]), "unknown field 'rol' (did you mean 'roll'?)"),
        (lambda r: r.update(q=r["q"][:-1]), "field 'q' has shape (3,)"),
        (lambda r: r.update(patch=r["patch"][:, :1]), "field 'patch' has shape"),
        (lambda r: r.update(object_id=r["object_id"].astype(np.int64) + 2**40), "overflows int32"),
        (lambda r: r.update(index=r["index"] + 0.5), "expected int32"),
        (lambda r: r["q"].__setitem__(0, np.nan), "non-finite"),
    ],
)
def test_bad_records(change, message):
    records = make_records(0, 4)
    change(records)
    with pytest.raises(DatasetError, match=None) as info:
        dataset.encode_shard(records, source="unit 0")
    assert message in str(info.value)
    assert str(info.value).startswith("unit 0: ")


# --- writing and resuming ----------------------------------------------------------------------


def test_manifest_and_totals(reference: Path):
    manifest = json.loads((reference / "manifest.json").read_text())
    assert manifest["complete"] is True
    assert [u["unit"] for u in manifest["units"]] == list(range(6))
    assert manifest["units"][4]["file"] == "shards/test-000004.npz"
    kept = {u: int((make_records(u, n)["q"] > np.float32(0.3)).sum()) for u, _, n in PLAN}
    totals = manifest["totals"]
    assert totals["records"] == sum(n for _, _, n in PLAN)
    assert totals["kept"] == sum(kept.values())
    assert totals["discarded"] == totals["records"] - totals["kept"]
    assert manifest["split_totals"]["test"]["kept"] == kept[4] + kept[5]
    for entry in manifest["units"]:
        data = (reference / entry["file"]).read_bytes()
        assert entry["sha256"] == hashlib.sha256(data).hexdigest()
        assert entry["bytes"] == len(data)
    assert json.loads((reference / "config.json").read_text()) == CONFIG
    assert manifest["metadata"] == METADATA
    # Sorted keys, no timestamps: the manifest is the canonical JSON of its content.
    text = (reference / "manifest.json").read_text()
    assert text == json.dumps(manifest, sort_keys=True, indent=1) + "\n"
    # The size estimate the README quotes matches what was written.
    assert totals["bytes"] == sum(dataset.estimate_dataset_bytes(n, n) for _, _, n in PLAN)


def test_resume_after_crash_gives_identical_bytes(tmp_path: Path, reference: Path):
    path = tmp_path / "ds"
    writer = DatasetWriter(path, CONFIG, metadata=METADATA, flush_seconds=0)
    for unit, split, n in PLAN[:2]:
        writer.write_unit(unit, split, make_records(unit, n))
    writer.flush_seconds = float("inf")  # unit 2's shard lands, the manifest is not updated
    writer.write_unit(2, "train", make_records(2, PLAN[2][2]))
    # The crash: a half-written temp shard and temp manifest are left behind and the process
    # dies (the kernel drops its folder lock).
    (path / "shards" / ".train-000003.npz.x1y2.tmp").write_bytes(b"PK\x03\x04 partial")
    (path / ".manifest.json.k9.tmp").write_text('{"units": [')
    writer._unlock()
    assert (path / "shards" / "train-000002.npz").exists()

    resumed = DatasetWriter(path, CONFIG, metadata=METADATA, flush_seconds=0)
    assert resumed.done_units() == {0, 1}  # unit 2's shard is not committed: it is redone
    assert not list(path.rglob("*.tmp"))
    for unit, split, n in PLAN:
        if unit not in resumed.done_units():
            resumed.write_unit(unit, split, make_records(unit, n))
    resumed.finish(expected_units=range(6))
    assert folder_bytes(path) == folder_bytes(reference)


_CRASH_SCRIPT = textwrap.dedent(
    """
    import importlib.util, os, signal, sys
    import numpy as np
    spec = importlib.util.spec_from_file_location("ds", sys.argv[1])
    ds = importlib.util.module_from_spec(spec)
    sys.modules["ds"] = ds
    spec.loader.exec_module(ds)  # dataset.py alone: no JAX import, fast start
    kill = os.environ.get("KILL_AT")  # e.g. "3b": SIGKILL before the 3rd os.replace, "3a" after
    replace, calls = os.replace, [0]
    def hooked(src, dst):
        calls[0] += 1
        if kill == f"{calls[0]}b":
            os.kill(os.getpid(), signal.SIGKILL)
        replace(src, dst)
        if kill == f"{calls[0]}a":
            os.kill(os.getpid(), signal.SIGKILL)
    ds.os.replace = hooked
    config, metadata, plan = CONFIG, METADATA, PLAN
    MAKE_RECORDS
    writer = ds.DatasetWriter(sys.argv[2], config, metadata=metadata, flush_seconds=0)
    for unit, split, n in plan:
        if unit not in writer.done_units():
            writer.write_unit(unit, split, make_records(unit, n))
    writer.finish(expected_units=[u for u, _, _ in plan])
    """
)


@pytest.mark.slow  # ~30 s: a writer killed at every stage, each resumed
def test_kill_minus_9_anywhere_then_resume(tmp_path: Path, reference: Path):
    """Real SIGKILLs before/after atomic renames (config, manifest, shards), then a clean run."""
    import inspect

    body = inspect.getsource(make_records).replace("dataset.", "ds.")
    script = tmp_path / "crash.py"
    script.write_text(
        _CRASH_SCRIPT.replace("CONFIG", repr(CONFIG))
        .replace("METADATA", repr(METADATA))
        .replace("PLAN", repr(PLAN))
        .replace("MAKE_RECORDS", body)
    )
    path = tmp_path / "ds"
    outcomes = []
    for kill in ["1b", "1a", "2a", "3b", "3a", "2b", "4a", "3a", "3b", None]:
        env = dict(os.environ, KILL_AT=kill or "")
        run = subprocess.run(
            [sys.executable, str(script), dataset.__file__, str(path)],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        outcomes.append(run.returncode)
        assert run.returncode in (0, -9), run.stderr
    assert outcomes == [-9] * 9 + [0]  # every planned kill hit
    assert folder_bytes(path) == folder_bytes(reference)


def test_rewriting_a_finished_unit(tmp_path: Path):
    path = tmp_path / "ds"
    with DatasetWriter(path, CONFIG, flush_seconds=0) as writer:
        info = writer.write_unit(0, "train", make_records(0, 5))
        assert writer.write_unit(0, "train", make_records(0, 5)) == info  # same bytes: no-op
        with pytest.raises(DatasetError, match="already finished with different contents"):
            writer.write_unit(0, "train", make_records(1, 5))
        with pytest.raises(DatasetError, match=r"unknown split 'tran' \(did you mean 'train'\?\)"):
            writer.write_unit(1, "tran", make_records(1, 5))
        with pytest.raises(DatasetError, match="unit id must be an integer"):
            writer.write_unit(-1, "train", make_records(1, 5))


def test_finish_checks_the_plan_without_listing_it(tmp_path: Path):
    """`finish(expected_units=...)` with a set or range asks for membership and length only: a
    plan of 10¹² units is checked at once (the units done bound the work, not the plan)."""
    with DatasetWriter(tmp_path / "ds", CONFIG, flush_seconds=0) as writer:
        for unit in (0, 1, 2, 7):
            writer.write_unit(unit, "train", make_records(unit, 3))
        start = time.perf_counter()
        with pytest.raises(DatasetError, match=r"999999999996 missing unit\(s\): 3, 4, 5, 6, 8,"):
            writer.finish(expected_units=range(10**12))
        with pytest.raises(DatasetError, match=r"1 unplanned unit\(s\): 7$"):
            writer.finish(expected_units=range(3))
        assert time.perf_counter() - start < 1.0
        # Other collections are copied first, as before: duplicates and order do not matter.
        with pytest.raises(DatasetError, match=r"2 missing unit\(s\): 3, 4$"):
            writer.finish(expected_units=[4, 7, 3, 0, 1, 2, 2])
        totals = writer.finish(expected_units={0, 1, 2, 7})
    assert totals["units"] == 4 and totals["records"] == 12


def test_different_config_is_refused(tmp_path: Path, reference: Path):
    path = tmp_path / "ds"
    write_plan(path)
    before = folder_bytes(path)
    changed = {**CONFIG, "grasps": {"count": 61, "unit_size": 10}}
    with pytest.raises(
        DatasetError, match=r"different config \(grasps\.count: 60 in the dataset, 61 now\)"
    ):
        DatasetWriter(path, changed, metadata=METADATA)
    with pytest.raises(DatasetError, match=r"different metadata \(metadata\.objects"):
        DatasetWriter(path, CONFIG, metadata={"objects": ["cube"]})
    with pytest.raises(DatasetError, match="different q_min"):
        DatasetWriter(path, CONFIG, metadata=METADATA, q_min=0.5)
    assert folder_bytes(path) == before  # nothing touched
    # The same config reopens the finished dataset, and finishing again changes no byte.
    write_plan(path)
    assert folder_bytes(path) == folder_bytes(reference)


def test_one_writer_at_a_time(tmp_path: Path):
    with DatasetWriter(tmp_path / "ds", CONFIG):
        with pytest.raises(DatasetError, match="another process is writing"):
            DatasetWriter(tmp_path / "ds", CONFIG)
    DatasetWriter(tmp_path / "ds", CONFIG).close()  # released on close


def test_unwritable_or_foreign_folder(tmp_path: Path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("not a folder")
    with pytest.raises(DatasetError, match=r"file.txt: exists and is not a folder"):
        DatasetWriter(blocker, CONFIG)
    with pytest.raises(DatasetError, match=r"file.txt/ds: not writable \("):
        DatasetWriter(blocker / "ds", CONFIG)
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "cat.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(DatasetError, match="not empty and holds no dataset"):
        DatasetWriter(foreign, CONFIG)
    assert (foreign / "cat.jpg").read_bytes() == b"\xff\xd8"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder(tmp_path: Path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        with pytest.raises(DatasetError, match="not writable"):
            DatasetWriter(folder, CONFIG)
    finally:
        folder.chmod(0o700)


def test_skipped_inputs_in_manifest(tmp_path: Path):
    with DatasetWriter(tmp_path / "ds", CONFIG) as writer:
        writer.skip("meshes/broken.obj", ValueError("meshes/broken.obj: no faces\n in file"))
        writer.finish()
    ds = open_dataset(tmp_path / "ds")
    assert ds.skipped == {"meshes/broken.obj": "meshes/broken.obj: no faces in file"}
    assert len(ds) == 0 and list(ds.iter_batches(4)) == []


# --- corruption --------------------------------------------------------------------------------


def _copy(reference: Path, tmp_path: Path) -> Path:
    path = tmp_path / "ds"
    for name, data in folder_bytes(reference).items():
        (path / name).parent.mkdir(parents=True, exist_ok=True)
        (path / name).write_bytes(data)
    return path


def test_flipped_byte_is_detected(tmp_path: Path, reference: Path):
    path = _copy(reference, tmp_path)
    shard = path / "shards" / "train-000001.npz"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    ds = open_dataset(path)
    with pytest.raises(
        DatasetError,
        match=r"1 of 6 shards failed verification: .*train-000001\.npz: checksum mismatch",
    ):
        ds.verify()
    with pytest.raises(DatasetError, match=r"train-000001\.npz: checksum mismatch"):
        list(ds.iter_batches(8))
    open_dataset(path, split="test").verify()  # the other split is fine
    # A resuming writer does not trust it: warned, not done, rewritten with the right bytes.
    with pytest.warns(DatasetWarning, match=r"train-000001\.npz: checksum mismatch.*rewritten"):
        writer = DatasetWriter(path, CONFIG, metadata=METADATA, flush_seconds=0)
    assert writer.done_units() == {0, 2, 3, 4, 5}
    writer.close()
    write_plan(path)
    assert folder_bytes(path) == folder_bytes(reference)


def test_truncated_and_missing_shards(tmp_path: Path, reference: Path):
    path = _copy(reference, tmp_path)
    shard = path / "shards" / "test-000005.npz"
    shard.write_bytes(shard.read_bytes()[:-100])
    ds = open_dataset(path, split="test")
    with pytest.raises(
        DatasetError, match=r"test-000005\.npz: truncated \(\d+ bytes, the manifest says \d+\)"
    ):
        ds.load_unit(5)
    shard.unlink()
    with pytest.raises(DatasetError, match=r"test-000005\.npz: shard of unit 5 is missing"):
        ds.verify()
    with pytest.raises(DatasetError, match="not a readable shard"):
        dataset.decode_shard(b"PK\x03\x04 garbage", source="x.npz")


def test_open_errors(tmp_path: Path, reference: Path):
    with pytest.raises(DatasetError, match="dataset folder not found"):
        open_dataset(tmp_path / "nothing")
    with pytest.raises(DatasetError, match=r"no split 'tset' \(did you mean 'test'\?\)"):
        open_dataset(reference, split="tset")
    unfinished = tmp_path / "unfinished"
    with DatasetWriter(unfinished, CONFIG, flush_seconds=0) as writer:
        writer.write_unit(0, "train", make_records(0, 5))
    with pytest.raises(DatasetError, match="not finished .1 units so far"):
        open_dataset(unfinished)
    assert len(open_dataset(unfinished, allow_incomplete=True)) == 5


# --- reading -----------------------------------------------------------------------------------


def _ids(batch) -> list[tuple[int, int]]:
    return list(zip(batch["seed"].tolist(), batch["index"].tolist()))


def test_every_kept_record_once_per_epoch(reference: Path):
    ds = open_dataset(reference, split="train")
    expected = {
        (10_000 + u, i)
        for u, split, n in PLAN
        if split == "train"
        for i in np.flatnonzero(make_records(u, n)["q"] > np.float32(0.3))
    }
    assert ds.n_kept() == len(expected) and len(ds) == sum(n for _, s, n in PLAN if s == "train")
    fields = ("patch", "q", "seed", "index")
    for seed in (None, 5):
        batches = list(ds.iter_batches(4, shuffle_seed=seed, fields=fields, window_shards=2))
        ids = [i for b in batches for i in _ids(b)]
        assert len(ids) == len(set(ids)) and set(ids) == expected
        assert [len(b["q"]) for b in batches[:-1]] == [4] * (len(batches) - 1)
        assert len(batches) == ds.n_batches(4)
        assert all(np.all(b["q"] > np.float32(0.3)) for b in batches)
        assert set(batches[0]) == set(fields) and batches[0]["patch"].shape[1:] == (3, 24, 24)
    dropped = list(ds.iter_batches(4, fields=fields, drop_last=True))
    assert len(dropped) == ds.n_batches(4, drop_last=True) == len(expected) // 4
    everything = [i for b in ds.iter_batches(5, min_q=None, fields=fields) for i in _ids(b)]
    assert len(everything) == len(ds)
    strict = [i for b in ds.iter_batches(5, min_q=0.5, fields=fields) for i in _ids(b)]
    assert len(strict) == ds.n_kept(0.5) < len(expected)


def test_shuffle_is_deterministic_and_resumable(reference: Path):
    ds = open_dataset(reference)

    def order(**kwargs):
        return [
            _ids(b) for b in ds.iter_batches(3, fields=("seed", "index"), window_shards=2, **kwargs)
        ]

    first = order(shuffle_seed=11, epoch=0)
    assert order(shuffle_seed=11, epoch=0) == first
    assert order(shuffle_seed=11, epoch=1) != first
    assert order(shuffle_seed=12, epoch=0) != first
    assert sorted(sum(first, [])) == sorted(sum(order(), []))  # a permutation of the plain order
    for start in (1, 4, len(first) - 1, len(first)):
        assert order(shuffle_seed=11, epoch=0, start_batch=start) == first[start:]


def test_skipped_windows_are_not_read(reference: Path, monkeypatch):
    ds = open_dataset(reference)
    full = list(ds.iter_batches(2, shuffle_seed=1, fields=("index",), window_shards=1))
    loaded = []
    original = dataset.Dataset._load

    def spy(self, unit, fields):
        loaded.append(unit.unit)
        return original(self, unit, fields)

    monkeypatch.setattr(dataset.Dataset, "_load", spy)
    tail = list(
        ds.iter_batches(
            2, shuffle_seed=1, fields=("index",), window_shards=1, start_batch=len(full) - 1
        )
    )
    assert [b["index"].tolist() for b in tail] == [full[-1]["index"].tolist()]
    assert len(loaded) <= 2  # the last shard (and the one before, if the batch straddles them)


def test_iter_batches_arguments(reference: Path):
    ds = open_dataset(reference)
    with pytest.raises(DatasetError, match=r"unknown field 'qq' \(did you mean 'q'\?\)"):
        ds.iter_batches(4, fields=("qq",))
    with pytest.raises(DatasetError, match="batch_size must be an integer >= 1"):
        ds.iter_batches(0)
    with pytest.raises(DatasetError, match="shuffle_seed must be"):
        ds.iter_batches(4, shuffle_seed=-1)
    assert ds.bytes_per_record == pytest.approx(
        dataset.RECORD_BYTES + dataset.shard_overhead_bytes() * 6 / len(ds)
    )
    assert ds.metadata == METADATA and ds.config == CONFIG and ds.complete
