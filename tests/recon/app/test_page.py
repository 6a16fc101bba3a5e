"""The page's own logic without a browser: the known-depth field, and each session's files."""

import pytest

pytest.importorskip("gradio", reason="recon-app needs Gradio (pip install 'geowizard-recon[app]')")

from recon.app.page import Sessions, parse_anchor
from recon.errors import InputError


def test_the_known_depth_field():
    assert parse_anchor("") is None and parse_anchor("   ") is None
    assert parse_anchor(" 240 320  2.5 ") == (240.0, 320.0, 2.5)
    for text in ("240 320", "a b c", "1 2 3 4"):
        with pytest.raises(InputError, match="ROW COL METRES"):
            parse_anchor(text)


def test_a_session_keeps_only_its_last_run_and_closing_removes_its_results_and_uploads(tmp_path):
    sessions = Sessions(tmp_path / "cache")
    upload = tmp_path / "cache" / "gradio-upload-3f2a" / "photo.jpg"
    upload.parent.mkdir(parents=True)
    upload.write_bytes(b"jpeg")
    elsewhere = tmp_path / "user" / "photo.jpg"  # a path from outside the cache is never removed
    elsewhere.parent.mkdir()
    elsewhere.write_bytes(b"jpeg")
    first = sessions.new_run("abc123", [str(upload), str(elsewhere)])
    (first / "mesh.glb").write_bytes(b"glb")
    second = sessions.new_run("abc123")
    assert second.is_dir() and not first.exists()
    other = sessions.new_run("other")
    sessions.close("abc123")
    assert not second.parent.exists() and not upload.exists() and not upload.parent.exists()
    assert elsewhere.exists()
    assert other.is_dir()  # another session's files stay
    assert sessions.new_run("../../etc").parent == tmp_path / "cache" / "sessions" / "etc"  # an id is never a path


def test_the_server_listens_on_this_machine_only_unless_told():
    from recon.app.cli import build_parser

    args = build_parser().parse_args([])
    assert (args.host, args.port, args.share, args.workers) == ("127.0.0.1", 7860, False, 1)
    assert args.max_upload_mb > 0 and args.max_pixels > 0 and args.time_limit > 0
