"""Records kept on disk (recon.spill) and the zip writer whose directory waits there (recon.stored_zip)."""

import io
import zipfile

import numpy as np
import pytest

from recon.spill import SpilledRecords
from recon.stored_zip import StoredZipWriter


def test_spilled_records_give_back_what_was_appended_in_any_order_of_reads_and_writes():
    rng = np.random.default_rng(0)
    expected = []
    with SpilledRecords([b"first", b""]) as records:
        expected += [b"first", b""]
        for _ in range(300):
            if rng.random() < 0.6 or not expected:
                record = rng.bytes(int(rng.integers(0, 40)))
                records.append(record)
                expected.append(record)
            else:  # a read between appends must not move where the next append goes
                at = int(rng.integers(-len(expected), len(expected)))
                assert records[at] == expected[at]
        assert list(records) == expected and len(records) == len(expected)
        assert records[np.int64(2)] == expected[2]
        with pytest.raises(IndexError):
            records[len(expected)]
        with pytest.raises(TypeError):
            records[1.0]
        records.clear()
        records.append(b"again")
        assert list(records) == [b"again"]


def test_spilled_tables_pickle_with_their_records():
    import pickle

    from recon.cues._io import FileList

    files = FileList()
    files += ["/out/a.png", "/out/ü.npy"]
    copy = pickle.loads(pickle.dumps(files))
    assert list(copy) == list(files) and isinstance(copy, FileList)
    copy.append("/out/c.png")  # the copy has a file of its own
    assert len(copy) == 3 and len(files) == 2


def write_zip(members: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with StoredZipWriter(buffer) as archive:
        for name, data in members.items():
            archive.add(name, data)
    return buffer.getvalue()


def test_the_stored_zip_is_read_by_zipfile_as_written():
    members = {"a.npy": b"alpha", "empty": b"", "ünïcode/名.npy": bytes(range(256)) * 3}
    with zipfile.ZipFile(io.BytesIO(write_zip(members))) as archive:
        assert archive.testzip() is None  # every member's CRC checked
        assert archive.namelist() == list(members)
        for info in archive.infolist():
            assert info.compress_type == zipfile.ZIP_STORED and info.date_time == (1980, 1, 1, 0, 0, 0)
            assert archive.read(info) == members[info.filename]
    assert write_zip(members) == write_zip(members)  # no clock in the bytes


def test_more_members_than_the_16_bit_count_get_zip64_end_records():
    members = {f"m{i}": i.to_bytes(3, "little") for i in range(70_000)}
    data = write_zip(members)
    assert b"PK\x06\x06" in data[-200:]  # the zip64 end of central directory record
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        assert len(archive.infolist()) == 70_000
        assert archive.read("m69999") == (69999).to_bytes(3, "little")


def test_a_failed_block_writes_no_directory():
    buffer = io.BytesIO()
    with pytest.raises(RuntimeError), StoredZipWriter(buffer) as archive:
        archive.add("a", b"1")
        raise RuntimeError("stop")
    with pytest.raises(zipfile.BadZipFile):
        zipfile.ZipFile(io.BytesIO(buffer.getvalue()))


def test_first_repeat_names_the_earliest_later_item_and_ignores_hash_collisions():
    from recon.spill import first_repeat

    names = ["a", "b", "c", "b", "a", "d"]
    pairs = lambda: ((name, index) for index, name in enumerate(names))
    hashes = np.array([hash(name) for name in names], np.int64)
    assert first_repeat(pairs, hashes.copy()) == (1, 3)  # "b" repeats at 3, before "a" at 4
    assert first_repeat(pairs) == (1, 3)  # the hashes computed from the pairs
    assert first_repeat(lambda: zip("abcd", range(4))) is None
    colliding = np.zeros(4, np.int64)  # four equal hashes, four different keys: no repeat
    assert first_repeat(lambda: zip("abcd", range(4)), colliding) is None
