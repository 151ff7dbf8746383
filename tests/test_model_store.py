"""Finding models: the cache, a checked download (from a local server: no internet), the errors."""

from __future__ import annotations

import dataclasses
import functools
import http.server
import socket
import threading

import pytest

from dynfilter.errors import InputError, UserError
from dynfilter_detectors.model_store import KNOWN_MODELS, model_dir, resolve_model, sha256_of

SHARED_SHA256 = "695e750a5d5754bb5a8d5325643b59282191a7e7a564e435a415fd3c578eab14"


@pytest.fixture
def serve(tmp_path):
    """Serve a folder over HTTP on 127.0.0.1; yields a function making URLs of its files."""
    folder = tmp_path / "served"
    folder.mkdir()
    handler = functools.partial(_QuietHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield folder, lambda name: f"http://127.0.0.1:{server.server_port}/{name}"
    server.shutdown()
    server.server_close()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


def _closed_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]  # closed again when the socket is: nothing listens there


def _point_known_model_at(monkeypatch, url: str):
    known = KNOWN_MODELS["yolox-nano"]
    monkeypatch.setitem(KNOWN_MODELS, "yolox-nano", dataclasses.replace(known, url=url))


def test_known_name_is_found_in_the_model_dir(monkeypatch, shared_dir):
    monkeypatch.setenv("DYNFILTER_MODEL_DIR", str(shared_dir / "models"))
    path = resolve_model("yolox-nano")
    assert path == shared_dir / "models" / "yolox_nano.onnx"
    assert sha256_of(path) == SHARED_SHA256  # the shared export is accepted as known-good


def test_default_model_dir_is_the_user_cache(monkeypatch):
    monkeypatch.delenv("DYNFILTER_MODEL_DIR", raising=False)
    assert model_dir().parts[-2:] == ("dynfilter", "models")


def test_offline_download_says_where_to_put_the_file(monkeypatch, tmp_path):
    monkeypatch.setenv("DYNFILTER_MODEL_DIR", str(tmp_path / "cache"))
    _point_known_model_at(monkeypatch, f"http://127.0.0.1:{_closed_port()}/yolox_nano.onnx")
    with pytest.raises(UserError) as error:
        resolve_model("yolox-nano")
    message = str(error.value)
    assert "download" in message and "failed" in message
    assert str(tmp_path / "cache" / "yolox_nano.onnx") in message
    assert list((tmp_path / "cache").iterdir()) == []  # no partial file left behind


def test_offline_switch_never_downloads_and_names_the_path(monkeypatch, tmp_path):
    import urllib.request

    def no_network(*args, **kwargs):
        raise AssertionError("DYNFILTER_OFFLINE is set: nothing may be downloaded")

    monkeypatch.setattr(urllib.request, "urlopen", no_network)
    monkeypatch.setenv("DYNFILTER_MODEL_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("DYNFILTER_OFFLINE", "1")
    with pytest.raises(UserError, match="DYNFILTER_OFFLINE is set") as error:
        resolve_model("yolox-nano")
    assert str(tmp_path / "cache" / "yolox_nano.onnx") in str(error.value)
    assert KNOWN_MODELS["yolox-nano"].url in str(error.value)
    monkeypatch.setenv("DYNFILTER_OFFLINE", "0")  # "0" is not offline: the download is tried
    with pytest.raises(AssertionError, match="nothing may be downloaded"):
        resolve_model("yolox-nano")


def test_download_is_checked_and_renamed_into_place(monkeypatch, tmp_path, serve, shared_dir):
    folder, url = serve
    (folder / "yolox_nano.onnx").write_bytes((shared_dir / "models" / "yolox_nano.onnx").read_bytes())
    monkeypatch.setenv("DYNFILTER_MODEL_DIR", str(tmp_path / "cache"))
    _point_known_model_at(monkeypatch, url("yolox_nano.onnx"))
    path = resolve_model("yolox-nano")
    assert path == tmp_path / "cache" / "yolox_nano.onnx"
    assert sha256_of(path) == SHARED_SHA256
    assert [p.name for p in (tmp_path / "cache").iterdir()] == ["yolox_nano.onnx"]


def test_checksum_mismatch_on_download_and_in_cache(monkeypatch, tmp_path, serve):
    folder, url = serve
    (folder / "yolox_nano.onnx").write_bytes(b"not the model")
    cache = tmp_path / "cache"
    monkeypatch.setenv("DYNFILTER_MODEL_DIR", str(cache))
    _point_known_model_at(monkeypatch, url("yolox_nano.onnx"))
    with pytest.raises(UserError, match="SHA-256") as error:
        resolve_model("yolox-nano")
    assert str(cache / "yolox_nano.onnx") in str(error.value)
    assert not (cache / "yolox_nano.onnx").exists()

    (cache / "yolox_nano.onnx").write_bytes(b"a corrupt cached copy")
    with pytest.raises(UserError, match="SHA-256") as error:
        resolve_model("yolox-nano")
    assert str(cache / "yolox_nano.onnx") in str(error.value)


def test_paths_and_unknown_names(tmp_path):
    model = tmp_path / "mine.onnx"
    model.write_bytes(b"x")
    assert resolve_model(str(model)) == model
    with pytest.raises(InputError, match="missing.onnx does not exist"):
        resolve_model(str(tmp_path / "missing.onnx"))
    with pytest.raises(UserError, match="did you mean 'yolox-nano'"):
        resolve_model("yolox-nan")
    with pytest.raises(UserError, match=r"model = '': expected a known model name \(yolox-nano"):
        resolve_model("")  # was "model file . does not exist"
    with pytest.raises(InputError, match=r"model = '.*': .* is a folder, expected an .onnx file"):
        resolve_model(str(tmp_path))
