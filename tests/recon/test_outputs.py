"""Safe outputs: sets of files that appear together, stale temporaries, outputs checked against inputs."""

import json
import os
import subprocess
import sys

import pytest

from recon.errors import InputError
from recon.io.atomic import write_bytes_atomic, write_json_atomic, write_json_list_atomic
from recon.io.outputs import atomic_output, check_outputs, make_folder, output_set, remove_stale_temporaries


def test_a_set_appears_only_when_every_file_is_complete(tmp_path):
    (tmp_path / "a.txt").write_text("old a")
    with pytest.raises(RuntimeError), output_set():
        write_bytes_atomic(tmp_path / "a.txt", b"new a")
        write_bytes_atomic(tmp_path / "b.txt", b"new b")
        assert (tmp_path / "a.txt").read_text() == "old a"  # nothing renamed yet
        raise RuntimeError("the third file failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"] and (tmp_path / "a.txt").read_text() == "old a"
    with output_set():
        write_bytes_atomic(tmp_path / "a.txt", b"new a")
        with output_set():  # nested sets join the outer one
            write_bytes_atomic(tmp_path / "b.txt", b"new b")
        assert not (tmp_path / "b.txt").exists()
    assert (tmp_path / "a.txt").read_text() == "new a" and (tmp_path / "b.txt").read_text() == "new b"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.txt"]


@pytest.mark.parametrize("items", [[], [{"m": [[1.5, 0], [0, 1]], "name": "ü"}, {}], [1, "two", [3]]])
def test_a_list_written_item_by_item_is_the_file_json_writes(tmp_path, items):
    head = {"camera_model": "OPENCV", "scene_box": {"near": 0.1, "aabb": [[-1, -1], [1, 1]]}}
    write_json_atomic(tmp_path / "whole.json", {**head, "frames": items})
    write_json_list_atomic(tmp_path / "streamed.json", head, "frames", iter(items))
    assert (tmp_path / "streamed.json").read_text() == (tmp_path / "whole.json").read_text()
    assert json.loads((tmp_path / "streamed.json").read_text())["frames"] == items
    with pytest.raises(ValueError, match="goes last"):
        write_json_list_atomic(tmp_path / "other.json", {"frames": []}, "frames", items)


def test_keyboard_interrupt_leaves_nothing_half_written(tmp_path):
    with pytest.raises(KeyboardInterrupt), output_set():
        make_folder(tmp_path / "cues" / "deep")
        write_bytes_atomic(tmp_path / "cues" / "deep" / "x.npy", b"x")
        raise KeyboardInterrupt
    assert not list(tmp_path.iterdir())  # the folders made inside the set are gone too


def test_stale_temporaries_of_dead_processes_are_removed_on_the_next_write(tmp_path):
    target = tmp_path / "mesh.ply"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f".mesh.ply.{dead.stdout.strip()}-abc123.tmp.ply"
    stale.write_bytes(b"half")
    alive = tmp_path / f".mesh.ply.{os.getppid()}-def456.tmp.ply"  # a running process: left alone
    alive.write_bytes(b"in progress")
    other = tmp_path / f".other.ply.{dead.stdout.strip()}-abc123.tmp.ply"  # another target: left alone
    other.write_bytes(b"x")
    write_bytes_atomic(target, b"done")
    assert not stale.exists() and alive.exists() and other.exists() and target.read_bytes() == b"done"
    assert remove_stale_temporaries(target) == []


def test_outputs_may_not_be_inputs_collide_or_be_folders(tmp_path):
    photo = tmp_path / "photo.png"
    photo.write_bytes(b"png")
    with pytest.raises(InputError, match="refusing to overwrite the input"):
        check_outputs([tmp_path / "mesh.ply", tmp_path / "sub" / ".." / "photo.png"], [photo])
    os.link(photo, tmp_path / "hardlink.png")
    with pytest.raises(InputError, match="refusing to overwrite the input"):
        check_outputs([tmp_path / "hardlink.png"], [photo])
    (tmp_path / "link.png").symlink_to(photo)
    with pytest.raises(InputError, match="refusing to overwrite the input"):
        check_outputs([tmp_path / "link.png"], [photo])
    with pytest.raises(InputError, match="two outputs would be the same file"):
        check_outputs([tmp_path / "a.png", tmp_path / "sub" / ".." / "a.png"], [])
    (tmp_path / "folder.ply").mkdir()
    with pytest.raises(InputError, match="existing folder"):
        check_outputs([tmp_path / "folder.ply"], [])
    with pytest.raises(InputError, match="is a file"):
        check_outputs([photo / "inside.ply"], [])
    check_outputs([tmp_path / "new" / "deeper" / "mesh.ply"], [photo])  # folders to create are fine


def test_atomic_output_refuses_a_folder_target(tmp_path):
    (tmp_path / "out.ply").mkdir()
    with pytest.raises(IsADirectoryError), atomic_output(tmp_path / "out.ply"):
        pass
    assert [p.name for p in tmp_path.iterdir()] == ["out.ply"]


def test_an_atomic_folder_appears_whole_or_not_at_all(tmp_path):
    from recon.io.outputs import atomic_folder

    target = tmp_path / "model"
    with pytest.raises(RuntimeError), atomic_folder(target) as staging:
        (staging / "weights.bin").write_bytes(b"half")
        raise RuntimeError("killed mid-write")
    assert list(tmp_path.iterdir()) == []  # neither the target nor a temporary
    with atomic_folder(target) as staging:
        (staging / "weights.bin").write_bytes(b"whole")
    assert (target / "weights.bin").read_bytes() == b"whole" and list(tmp_path.iterdir()) == [target]
    with pytest.raises(FileExistsError), atomic_folder(target):
        pass
    with atomic_folder(target, replace=True) as staging:
        (staging / "other.bin").write_bytes(b"new")
    assert sorted(p.name for p in target.iterdir()) == ["other.bin"]


def test_a_large_output_set_appears_whole_or_not_at_all(tmp_path):
    # the waiting list lives in a temporary file: enough files to need several reads of it
    names = [f"frame_{i:05d}_{'x' * 40}.npy" for i in range(3000)]
    with output_set():
        for name in names:
            write_bytes_atomic(tmp_path / name, name.encode())
        assert not any((tmp_path / name).exists() for name in names)
    assert all((tmp_path / name).read_bytes() == name.encode() for name in names)
    failed = tmp_path / "failed"
    failed.mkdir()
    with pytest.raises(RuntimeError), output_set():
        for name in names:
            write_bytes_atomic(failed / name, b"x")
        raise RuntimeError("stop")
    assert list(failed.iterdir()) == []  # no target and no temporary


def test_a_clash_names_both_files_and_generators_are_walked_once(tmp_path):
    photo = tmp_path / "photo.png"
    photo.write_bytes(b"png")
    (tmp_path / "link.png").symlink_to(photo)
    inputs = lambda: (p for p in [tmp_path / "other.png", photo])
    with pytest.raises(InputError, match=f"refusing to overwrite the input {photo}, .*link.png$"):
        check_outputs((p for p in [tmp_path / "a.ply", tmp_path / "link.png"]), inputs())
    plan = (tmp_path / name for name in ("a.ply", "b.ply", "sub/../a.ply"))
    with pytest.raises(InputError, match=r"two outputs would be the same file \(.*/a\.ply and .*/sub/\.\./a\.ply\)"):
        check_outputs(plan, [])
    with pytest.raises(InputError, match=r"\(.*/c\.ply and .*/c\.ply\)"):
        check_outputs([tmp_path / "c.ply", tmp_path / "c.ply"], inputs())
    check_outputs(iter([tmp_path / "d.ply"]), inputs())  # no clash: nothing raised
