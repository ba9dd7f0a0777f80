"""Datasets (training.datasets): layout, labels, determinism, resumption and refusals.

Everything runs on tiny datasets: a handful of 4-6 s episodes, two episodes per shard.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

import rover_fdir_env
from classifiers.signatures import structural_signature
from rover_fdir_env import plumbing
from rover_fdir_env.fault_classes import CLASSES_WITH_NO_FAULT, NO_FAULT, fault_class
from rover_fdir_env.parameters import RoverParameters
from rover_fdir_env.residuals import ResidualSuite
from rover_fdir_env.scenarios import SamplerConfig, ScenarioSampler
from rover_fdir_env.simulation import simulate_batch
from training.datasets import (
    DatasetConfig,
    RegeneratedEpisodes,
    ResidualWindows,
    episode_record,
    episode_scenario,
    fingerprint,
    generate_dataset,
    load_dataset,
    make_shard,
    read_manifest,
    sample_rows,
    simulate_arrays,
    store_shard,
    suite_config,
)

from support import N_NOISY, ROOT, ROVER_FDIR, files

SAMPLER = SamplerConfig(duration=4.0, onset=(1.0, 3.0))
# Seed 0 gives: gain on torque_left, step on torque_4 (merged into torque_right), two fault-free
# episodes, an intermittent position_z fault; 3 shards, the last one holding a single episode.
CONFIG = DatasetConfig(sampler=SAMPLER, n_episodes=5, seed=0, stride=10, shard_size=2)
SHARDS = [f"data/shard-{k:05d}.parquet" for k in range(3)]
METADATA = ["README.md", "SHA256SUMS", "episodes.parquet", "manifest.json"]


def set_checksum(folder: Path, name: str, digest: str | None = None) -> None:
    """Put ``name``'s line in SHA256SUMS (its actual digest unless one is given)."""
    path = folder / "SHA256SUMS"
    lines = [line for line in path.read_text().splitlines() if not line.endswith(f"  {name}")]
    digest = digest or hashlib.sha256((folder / name).read_bytes()).hexdigest()
    path.write_text("".join(f"{line}\n" for line in sorted([*lines, f"{digest}  {name}"])))


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """CONFIG generated in one process, uninterrupted."""
    return generate_dataset(tmp_path_factory.mktemp("reference"), CONFIG, workers=1, progress=False)


@pytest.fixture(scope="module")
def arrays(reference):
    return load_dataset(reference)


def copy_of(reference: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(reference, tmp_path / "copy"))


# --- layout and manifest ---------------------------------------------------------------------


def test_generate_writes_manifest_card_episodes_shards_and_checksums(reference):
    content = files(reference)
    assert sorted(content) == sorted([*METADATA, *SHARDS])
    sums = dict(reversed(line.split("  ")) for line in content["SHA256SUMS"].decode().splitlines())
    assert sorted(sums) == sorted([*METADATA[:1], *METADATA[2:], *SHARDS])
    for name, digest in sums.items():
        assert hashlib.sha256(content[name]).hexdigest() == digest
    for name in SHARDS:
        table = pq.read_table(reference / name)
        assert table.column_names[:3] == ["episode", "time", "label"]
        assert len(table.column_names) == 3 + N_NOISY
        assert all(table.schema.field(c).type == pa.float32() for c in table.column_names[3:])
        assert table.schema.field("time").metadata == {b"unit": b"s"}
        assert table.schema.field("output.accel_x:measured-forward").metadata == {b"unit": b"m/s^2"}
        assert table.schema.field("input.voltage_left:invsim_imu-measured").metadata == {
            b"unit": b"V"
        }


def test_dataframe_tools_open_the_data_folder_in_one_call(reference, arrays):
    """pandas, pyarrow.dataset and (if installed) polars read data/ as one table; the labels
    table and sha256sum agree with the dataset."""
    pandas = pytest.importorskip("pandas")
    import pyarrow.dataset

    frame = pandas.read_parquet(reference / "data")
    assert len(frame) == arrays.residuals.shape[0] * arrays.residuals.shape[1]
    assert list(frame.columns[3:]) == list(arrays.residual_names)
    table = pyarrow.dataset.dataset(reference / "data").to_table()
    assert table.num_rows == len(frame)
    np.testing.assert_array_equal(
        frame["output.accel_x:measured-forward"].to_numpy().reshape(arrays.labels.shape),
        arrays.residuals[..., arrays.residual_names.index("output.accel_x:measured-forward")],
    )
    episodes = pandas.read_parquet(reference / "episodes.parquet")
    assert episodes["episode"].tolist() == [e["episode"] for e in arrays.episodes]
    assert episodes["fault_class"].tolist() == [e["fault_class"] for e in arrays.episodes]
    faulty = episodes[episodes["fault_class"] != "no_fault"]
    assert set(faulty["magnitude_unit"]) <= {"N m", "1", "m", "rad", "m/s^2", "rad/s", "V", ""}
    checked = subprocess.run(
        ["sha256sum", "-c", "SHA256SUMS"], cwd=reference, capture_output=True, text=True
    )
    assert checked.returncode == 0, checked.stdout + checked.stderr
    card = (reference / "README.md").read_text()
    assert fingerprint(CONFIG) in card and 'pandas.read_parquet(f"{folder}/data")' in card
    snippet = card.split("```python\n", 1)[1].split("```", 1)[0]
    exec(snippet.replace("path/to/this/folder", str(reference)), {})  # runs with our packages
    assert all(f"`{column}`" in card for column in episodes.columns)  # the card names each one
    try:
        import polars
    except ImportError:
        return
    assert polars.scan_parquet(reference / "data" / "*.parquet").collect().height == len(frame)


def test_a_version_1_dataset_is_refused_naming_its_version(reference, tmp_path):
    folder = copy_of(reference, tmp_path)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["format_version"] = 1
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"format version 1; this rover-fdir reads version 3"):
        load_dataset(folder)


def test_manifest_describes_the_dataset(reference):
    manifest = read_manifest(reference)
    names = ResidualSuite(suite_config(CONFIG)).names
    assert manifest["format"] == "rover-fdir-dataset"
    assert manifest["project_version"] == rover_fdir_env.__version__
    assert manifest["fingerprint"] == fingerprint(CONFIG)
    assert DatasetConfig.from_mapping(manifest["config"]) == CONFIG
    assert manifest["config"]["sampler"]["duration"] == 4.0
    assert manifest["config"]["seed"] == 0
    assert manifest["sample_period"] == pytest.approx(0.1)
    assert manifest["residual_names"] == list(names) and len(names) == N_NOISY
    assert manifest["class_names"] == list(CLASSES_WITH_NO_FAULT)
    parameters = json.loads(json.dumps(dataclasses.asdict(RoverParameters())))
    assert manifest["parameters"] == parameters
    signature = structural_signature(names)
    stored = manifest["signature_matrix"]
    assert stored["modes"] == list(signature.modes)
    assert stored["residuals"] == list(signature.residual_names)
    matrix = np.array(stored["matrix"])
    assert matrix.shape == (len(stored["residuals"]), len(stored["modes"]))
    np.testing.assert_array_equal(matrix, signature.matrix.astype(int))
    assert 0 < matrix.sum() < matrix.size


def test_fingerprint_follows_the_config():
    assert fingerprint(CONFIG) == fingerprint(DatasetConfig.from_mapping(CONFIG.to_mapping()))
    for change in (
        {"seed": 1},
        {"n_episodes": 6},
        {"stride": 5},
        {"sampler": dataclasses.replace(SAMPLER, noise_level=2.0)},
    ):
        assert fingerprint(dataclasses.replace(CONFIG, **change)) != fingerprint(CONFIG)


# --- loading ---------------------------------------------------------------------------------


def test_load_dataset_shapes(arrays):
    assert arrays.residuals.shape == (5, 40, N_NOISY) and arrays.residuals.dtype == np.float32
    assert arrays.labels.shape == (5, 40) and arrays.labels.dtype == np.int64
    np.testing.assert_allclose(arrays.time, np.arange(1, 41) * 0.1, rtol=1e-6)
    assert arrays.residual_names == ResidualSuite(suite_config(CONFIG)).names
    assert arrays.class_names == CLASSES_WITH_NO_FAULT
    assert [e["episode"] for e in arrays.episodes] == list(range(5))
    subset = arrays.subset([4, 1])
    assert [e["episode"] for e in subset.episodes] == [4, 1]
    np.testing.assert_array_equal(subset.residuals[0], arrays.residuals[4])


def test_labels_agree_with_episode_records(arrays):
    kinds = set()
    for k, (record, labels) in enumerate(zip(arrays.episodes, arrays.labels, strict=True)):
        scenario = episode_scenario(CONFIG, k)
        expected_record = json.loads(json.dumps(episode_record(scenario, k)))
        assert json.dumps(record, sort_keys=True) == json.dumps(expected_record, sort_keys=True)
        if record["fault_class"] == NO_FAULT:
            assert record["n_faults"] == 0 and np.isnan(record["onset"])
            np.testing.assert_array_equal(labels, 0)
            kinds.add("fault-free")
            continue
        assert record["fault_class"] == fault_class(scenario.faults[0])
        assert record["onset"] == scenario.faults[0].onset
        index = CLASSES_WITH_NO_FAULT.index(record["fault_class"])
        expected = np.where(arrays.time >= record["onset"], index, 0)
        np.testing.assert_array_equal(labels, expected)
        assert labels[0] == 0 and labels[-1] == index > 0
        kinds.add(record["fault_mode"])
    # the seed covers fault-free episodes and a merged mode (torque_4 -> torque_right)
    assert {"fault-free", "process.torque_4"} <= kinds
    assert arrays.episodes[1]["fault_class"] == "process.torque_right"


def test_stored_residuals_equal_a_fresh_simulation(arrays):
    """A shard batches two episodes; simulating one alone, every 10 ms row kept
    (``simulate_batch``), gives the same numbers, each sample the mean of the 100 Hz residuals
    over the stride that ends at its time (bit for bit, as float32)."""
    rows = sample_rows(CONFIG)
    for k in (0, 3, 4):
        run = simulate_batch([episode_scenario(CONFIG, k)], suite_config(CONFIG))[0]
        for sample in (0, 7, len(rows) - 1):
            block = run.residuals[rows[sample] - CONFIG.stride + 1 : rows[sample] + 1]
            stored = arrays.residuals[k, sample]
            assert np.array_equal(stored, block.mean(axis=0).astype(np.float32), equal_nan=True)


# --- determinism -----------------------------------------------------------------------------


def test_episode_scenario_is_a_function_of_config_and_index():
    later = [episode_scenario(CONFIG, k) for k in (4, 3, 2, 1, 0)][::-1]
    first = [episode_scenario(CONFIG, k) for k in range(5)]
    assert first == later
    # the episode count and shard size do not enter
    other_layout = dataclasses.replace(CONFIG, n_episodes=50, shard_size=7, stride=5)
    assert [episode_scenario(other_layout, k) for k in range(5)] == first
    # episode k is drawn from SeedSequence(seed, spawn_key=(k,)) alone
    sampler = ScenarioSampler(SAMPLER)
    assert sampler.sample(np.random.SeedSequence(0, spawn_key=(3,))) == first[3]
    assert len({s.seed for s in first}) == 5
    reseeded = [episode_scenario(dataclasses.replace(CONFIG, seed=1), k) for k in range(5)]
    assert all(a != b for a, b in zip(first, reseeded, strict=True))


def test_data_do_not_depend_on_the_worker_count(reference, tmp_path):
    """workers=2 (spawned processes) writes byte-identical files to workers=1."""
    folder = generate_dataset(tmp_path / "two", CONFIG, workers=2, progress=False)
    assert files(folder) == files(reference)


def test_killed_generation_resumes_to_identical_files(tmp_path):
    """SIGKILL the CLI after its first shard, run it again: same files as an uninterrupted run."""
    sampler_file = tmp_path / "sampler.toml"
    sampler_file.write_text("duration = 6.0\nonset = [1.0, 5.0]\n")
    config = DatasetConfig(
        sampler=SamplerConfig(duration=6.0, onset=(1.0, 5.0)),
        n_episodes=24,
        seed=5,
        stride=10,
        shard_size=2,
    )
    folder = tmp_path / "killed"
    command = [
        *ROVER_FDIR,
        "generate",
        "--out", str(folder),
        "--episodes", "24",
        "--seed", "5",
        "--shard-size", "2",
        "--workers", "1",
        "--sampler", str(sampler_file),
    ]  # fmt: skip
    env = {**os.environ, "NUMBA_NUM_THREADS": "1"}
    process = subprocess.Popen(
        command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    sums = folder / "SHA256SUMS"

    def complete() -> list[str]:
        text = sums.read_text() if sums.exists() else ""
        return [line for line in text.splitlines() if "  data/" in line]

    deadline = time.monotonic() + 300.0  # room for a cold numba cache
    while not complete() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    process.send_signal(signal.SIGKILL)
    assert process.wait() == -signal.SIGKILL, "the generation ended before it could be killed"
    assert 1 <= len(complete()) < 12, "the kill should land mid-run"
    # What a kill at a worse moment leaves: a temporary file, a shard without its checksum
    # and one whose checksum no longer matches.
    (folder / "data" / ".shard-00009.parquet.k1ll3d.tmp").write_bytes(b"partial")
    (folder / "data" / "shard-00010.parquet").write_bytes(b"half a shard")
    (folder / "data" / "shard-00011.parquet").write_bytes(b"stale")
    set_checksum(folder, "data/shard-00011.parquet", "0" * 64)

    finished = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    assert finished.returncode == 0, finished.stderr
    assert "24 episodes in 12 shards" in finished.stdout

    clean = generate_dataset(tmp_path / "clean", config, workers=1, progress=False)
    assert files(folder) == files(clean)  # same names (no .tmp left), same bytes
    assert len(files(clean)) == len(METADATA) + 12


def _running(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie waiting for its reaper does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(sys.platform != "linux", reason="the kernel's parent-death signal is Linux's")
def test_pool_workers_die_quietly_with_a_killed_parent(tmp_path):
    """``kill -9`` of a ``generate --workers 2`` leaves no worker running on and no
    BrokenPipeError traceback from one handing its shard to nobody."""
    folder = tmp_path / "killed"
    command = [
        *ROVER_FDIR, "generate", "--out", str(folder), "--episodes", "400", "--shard-size", "4",
        "--workers", "2",
    ]  # fmt: skip
    errors = tmp_path / "stderr.txt"
    with open(errors, "w") as stderr:
        process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr)
        children = Path(f"/proc/{process.pid}/task/{process.pid}/children")
        deadline = time.monotonic() + 300.0  # room for a cold numba cache
        while process.poll() is None and time.monotonic() < deadline:
            if len(list((folder / "data").glob("shard-*.parquet"))) >= 2:
                break
            time.sleep(0.01)
        workers = [int(pid) for pid in children.read_text().split()]
        process.send_signal(signal.SIGKILL)
        assert process.wait() == -signal.SIGKILL, "the generation ended before it could be killed"
        deadline = time.monotonic() + 20.0
        while any(_running(pid) for pid in workers):
            assert time.monotonic() < deadline, "a worker outlived its parent"
            time.sleep(0.05)
    assert len(workers) >= 2
    assert "Traceback" not in errors.read_text()


# --- refusals --------------------------------------------------------------------------------


def test_corrupted_shard_is_refused_then_regenerated(reference, tmp_path, caplog, monkeypatch):
    folder = copy_of(reference, tmp_path)
    path = folder / SHARDS[1]
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    data[len(data) // 2 + 1] ^= 0x55
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"shard-00001\.parquet is missing, incomplete or corrupt"):
        load_dataset(folder)
    (folder / SHARDS[2]).unlink()
    with pytest.raises(ValueError, match=r"shard-00001\.parquet"):
        load_dataset(folder)
    monkeypatch.setattr(plumbing, "PROGRESS_LINE_INTERVAL_S", 0.0)  # a line at every tenth
    with caplog.at_level(logging.INFO, logger="training.datasets"):
        generate_dataset(folder, CONFIG, workers=1, progress=False)  # remakes exactly those two
    assert files(folder) == files(reference)
    said = [r.getMessage() for r in caplog.records]  # what a run without a bar says
    assert said == [f"{folder}: 2 of 3 shards", f"{folder}: 3 of 3 shards"]


def test_a_changed_label_table_or_a_lost_checksum_file_is_refused_then_restored(
    reference, tmp_path
):
    """Every file's checksum is verified on load, not only the shards': a label table that
    pandas would read as the dataset's is refused, and so is a folder without SHA256SUMS (which
    is not blamed on an intact shard); generating again restores both."""
    folder = copy_of(reference, tmp_path)
    (folder / "episodes.parquet").write_bytes(b"junk")
    with pytest.raises(ValueError, match=r"episodes\.parquet is missing or was changed"):
        load_dataset(folder)
    (folder / "SHA256SUMS").unlink()
    with pytest.raises(ValueError, match=r"unfinished \(SHA256SUMS does not list episodes"):
        load_dataset(folder)
    generate_dataset(folder, CONFIG, workers=1, progress=False)
    assert files(folder) == files(reference)


@pytest.mark.parametrize("edit", ["n_episodes", "config"])
def test_a_manifest_edited_under_its_fingerprint_is_rewritten_not_signed(
    reference, tmp_path, caplog, edit
):
    """Generating into a dataset whose manifest was edited by hand (its fingerprint kept) must
    not stamp a checksum on the edit: it writes the dataset's own manifest again."""
    folder = copy_of(reference, tmp_path)
    manifest = json.loads((folder / "manifest.json").read_text())
    if edit == "config":
        manifest["config"] = None
    else:
        manifest["config"]["n_episodes"] = 2
    (folder / "manifest.json").write_text(json.dumps(manifest))
    generate_dataset(folder, CONFIG, workers=1, progress=False)
    assert "manifest.json differs from this dataset's; rewritten" in caplog.text
    assert files(folder) == files(reference)
    assert load_dataset(folder).residuals.shape == load_dataset(reference).residuals.shape


@pytest.mark.parametrize(
    "content", [b"this is no parquet file", "truncated"], ids=["junk", "truncated"]
)
def test_unreadable_shard_with_a_matching_checksum_is_refused(reference, tmp_path, content):
    folder = copy_of(reference, tmp_path)
    path = folder / SHARDS[0]
    if content == "truncated":
        content = path.read_bytes()[: path.stat().st_size // 2]
    path.write_bytes(content)
    set_checksum(folder, SHARDS[0])
    with pytest.raises(ValueError, match=r"shard-00000\.parquet is corrupted or not a rover-fdir"):
        load_dataset(folder)


def test_parquet_file_without_dataset_metadata_is_refused(reference, tmp_path):
    folder = copy_of(reference, tmp_path)
    path = folder / SHARDS[0]
    pq.write_table(pq.read_table(path).replace_schema_metadata({}), path)
    set_checksum(folder, SHARDS[0])
    with pytest.raises(ValueError, match=r"shard-00000\.parquet is corrupted or not a rover-fdir"):
        load_dataset(folder)


def test_shard_of_another_dataset_is_refused(reference, tmp_path):
    other = generate_dataset(
        tmp_path / "other", dataclasses.replace(CONFIG, seed=9), workers=1, progress=False
    )
    folder = copy_of(reference, tmp_path)
    shutil.copyfile(other / SHARDS[0], folder / SHARDS[0])
    set_checksum(folder, SHARDS[0])
    with pytest.raises(ValueError, match=r"shard-00000\.parquet belongs to another dataset"):
        load_dataset(folder)


@pytest.mark.parametrize(
    ("manifest", "message"),
    [
        ('{"hello": "world"}\n', "is not a rover-fdir dataset manifest"),
        ('{"format": "rover-fdir-dataset", "format_version": 99}', "format version 99"),
        ("[1, 2, 3]", "is not a rover-fdir dataset manifest"),
        ("{ not json", "is not a rover-fdir manifest"),
        (b"\xff\xfe\x00garbage", "is not a rover-fdir manifest"),
    ],
    ids=["other-json", "future-version", "json-list", "broken-json", "binary"],
)
def test_foreign_manifest_is_refused_by_load_and_generate(tmp_path, manifest, message):
    folder = tmp_path / "foreign"
    folder.mkdir()
    path = folder / "manifest.json"
    if isinstance(manifest, bytes):
        path.write_bytes(manifest)
    else:
        path.write_text(manifest)
    before = files(folder)
    with pytest.raises(ValueError, match=message):
        load_dataset(folder)
    with pytest.raises(ValueError, match=message):
        generate_dataset(folder, CONFIG, workers=1, progress=False)
    with pytest.raises(ValueError, match=message):
        RegeneratedEpisodes(folder)
    assert files(folder) == before  # nothing written, nothing replaced


def test_non_dataset_folder_is_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("not a dataset")
    with pytest.raises(ValueError, match="is not a rover-fdir dataset \\(no manifest.json\\)"):
        load_dataset(tmp_path)
    with pytest.raises(ValueError, match="no manifest.json"):
        load_dataset(tmp_path / "does-not-exist")


def test_folder_of_another_dataset_is_refused(reference, tmp_path):
    folder = copy_of(reference, tmp_path)
    before = files(folder)
    for change in ({"seed": 1}, {"n_episodes": 7}, {"scenarios_only": True}):
        with pytest.raises(ValueError, match="holds another dataset"):
            generate_dataset(
                folder, dataclasses.replace(CONFIG, **change), workers=1, progress=False
            )
    assert files(folder) == before


def test_dataset_of_another_version_is_refused_with_that_version(tmp_path, monkeypatch):
    """Another version's suite may give other residuals (0.2.0 added the noise levels): its
    dataset is refused by name of its version, on loading and on generating into its folder."""
    folder = tmp_path / "old"
    monkeypatch.setattr(rover_fdir_env, "__version__", "0.0.9")
    generate_dataset(folder, CONFIG, workers=1, progress=False)
    monkeypatch.undo()
    before = files(folder)
    with pytest.raises(ValueError, match="written by rover-fdir 0.0.9, this is "):
        load_dataset(folder)
    with pytest.raises(ValueError, match="holds another dataset of rover-fdir 0.0.9"):
        generate_dataset(folder, CONFIG, workers=1, progress=False)
    assert files(folder) == before


def test_bad_dataset_config_is_refused():
    for field, value in (("n_episodes", 0), ("stride", -1), ("shard_size", 1.5), ("seed", -2)):
        with pytest.raises(ValueError, match=f"DatasetConfig.{field}"):
            DatasetConfig(sampler=SAMPLER, **{field: value})


# --- scenarios only ----------------------------------------------------------------------------


def test_scenarios_only_dataset_regenerates_the_stored_arrays(arrays, tmp_path):
    config = dataclasses.replace(CONFIG, scenarios_only=True)
    folder = generate_dataset(tmp_path / "scenarios", config, workers=1, progress=False)
    assert sorted(files(folder)) == METADATA
    regenerated = load_dataset(folder)
    assert np.array_equal(regenerated.residuals, arrays.residuals)
    assert np.array_equal(regenerated.labels, arrays.labels)
    assert regenerated.residuals.dtype == np.float32 and regenerated.labels.dtype == np.int64
    # stored times are float32, regenerated ones float64
    np.testing.assert_allclose(regenerated.time, arrays.time, rtol=1e-6)
    assert regenerated.residual_names == arrays.residual_names
    assert regenerated.class_names == arrays.class_names
    assert json.dumps(regenerated.episodes, sort_keys=True) == json.dumps(
        json.loads(json.dumps(arrays.episodes)), sort_keys=True
    )

    dataset = RegeneratedEpisodes(folder, batch_size=2)
    assert isinstance(dataset, torch.utils.data.IterableDataset) and len(dataset) == 5
    loader = torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=0)
    pairs = list(loader)
    assert len(pairs) == 5
    assert all(x.dtype == torch.float32 and y.dtype == torch.int64 for x, y in pairs)
    assert np.array_equal(np.stack([x.numpy() for x, _ in pairs]), arrays.residuals)
    assert np.array_equal(np.stack([y.numpy() for _, y in pairs]), arrays.labels)
    batched = list(torch.utils.data.DataLoader(RegeneratedEpisodes(folder), batch_size=5))
    assert len(batched) == 1 and batched[0][0].shape == (5, 40, N_NOISY)
    assert np.array_equal(batched[0][0].numpy(), arrays.residuals)


def test_episodes_past_a_dataset_are_those_a_larger_one_stores(arrays, tmp_path):
    """``simulate_arrays`` past ``n_episodes`` draws further episodes of the same sampler and
    seed: episodes 5 and 6 of CONFIG are what a 7-episode dataset of it holds there."""
    larger = dataclasses.replace(CONFIG, n_episodes=7)
    stored = load_dataset(generate_dataset(tmp_path / "larger", larger, workers=1, progress=False))
    fresh = simulate_arrays(CONFIG, range(5, 7))
    assert np.array_equal(fresh.residuals, stored.residuals[5:])
    assert np.array_equal(fresh.labels, stored.labels[5:])
    assert [record["episode"] for record in fresh.episodes] == [5, 6]
    assert fresh.residual_names == arrays.residual_names and fresh.class_names == arrays.class_names
    # a loaded set knows its dataset, and so do its subsets
    assert arrays.source == CONFIG and arrays.subset([1, 2]).source == CONFIG


def test_a_worker_returning_the_wrong_shard_is_refused(tmp_path):
    """Whoever stores a shard checks its bytes are that shard of this dataset (a worker of
    another version or config makes another fingerprint)."""
    shard_1 = make_shard(CONFIG.to_mapping(), 1)
    with pytest.raises(ValueError, match=r"shard 0 came back as shard 1 of dataset"):
        store_shard(tmp_path, CONFIG, 0, shard_1)
    other = make_shard(dataclasses.replace(CONFIG, seed=9).to_mapping(), 0)
    with pytest.raises(ValueError, match=r"run the same rover-fdir version \(.*\) on every worker"):
        store_shard(tmp_path, CONFIG, 0, other)
    with pytest.raises(ValueError, match=r"shard 0 came back unreadable"):
        store_shard(tmp_path, CONFIG, 0, b"not parquet")
    assert list(tmp_path.iterdir()) == []
    store_shard(tmp_path, CONFIG, 1, shard_1)
    assert (tmp_path / "data" / "shard-00001.parquet").read_bytes() == shard_1


# --- windows -----------------------------------------------------------------------------------


def test_windows_are_causal_and_labelled_at_their_last_step(reference, arrays):
    windows = ResidualWindows(reference, window=8, stride=3)  # read from the stored shards
    n_episodes, n_samples = arrays.labels.shape
    ends = list(range(7, n_samples, 3))
    assert isinstance(windows, torch.utils.data.Dataset) and len(windows) == n_episodes * len(ends)
    for index in (0, 1, len(ends), len(windows) - 1):
        episode, end = windows.episode_and_end(index)
        assert end == ends[index % len(ends)] and episode == index // len(ends)
        x, y = windows[index]
        assert x.shape == (8, len(arrays.residual_names)) and x.dtype == torch.float32
        np.testing.assert_array_equal(x.numpy(), arrays.residuals[episode, end - 7 : end + 1])
        assert int(y) == arrays.labels[episode, end]
    with pytest.raises(IndexError):
        windows[len(windows)]
    with pytest.raises(ValueError, match="ResidualWindows.window is 41 samples"):
        ResidualWindows(arrays, window=41)
    batch = next(iter(torch.utils.data.DataLoader(windows, batch_size=4)))
    assert batch[0].shape == (4, 8, len(arrays.residual_names)) and batch[1].shape == (4,)


def test_a_shard_too_large_to_simulate_at_once_is_refused_and_only_that():
    """An hour-long episode holds about 0.58 GB of residuals and estimates while simulated: 32
    of them at once are refused, one is not, and a scenarios-only dataset simulates none."""
    hour = SamplerConfig(duration=3600.0)
    with pytest.raises(ValueError, match=r"DatasetConfig.shard_size 32 .* about 18.4 GB"):
        DatasetConfig(sampler=hour, n_episodes=64)
    assert DatasetConfig(sampler=hour, n_episodes=1).n_shards == 1
    assert DatasetConfig(sampler=hour, n_episodes=64, scenarios_only=True).n_shards == 2
