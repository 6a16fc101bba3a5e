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
    sessions = Sessions(tmp_path / "sessions")
    upload = tmp_path / "gradio-upload-3f2a" / "photo.jpg"
    upload.parent.mkdir()
    upload.write_bytes(b"jpeg")
    first = sessions.new_run("abc123", [str(upload)])
    (first / "mesh.glb").write_bytes(b"glb")
    second = sessions.new_run("abc123")
    assert second.is_dir() and not first.exists()
    other = sessions.new_run("other")
    sessions.close("abc123")
    assert not second.parent.exists() and not upload.exists() and not upload.parent.exists()
    assert other.is_dir()  # another session's files stay
    assert sessions.new_run("../../etc").parent == tmp_path / "sessions" / "etc"  # a session id is never a path
