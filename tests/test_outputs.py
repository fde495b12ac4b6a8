"""Output folders: local, and in an S3-compatible object store (moto's server)."""

from __future__ import annotations

import fsspec

from plas.store.outputs import OutputFolder, join, local_file


def test_a_local_folder_is_its_own_cache(tmp_path):
    folder = OutputFolder(tmp_path / "model")
    folder.local_path("best.pt").write_bytes(b"weights")
    assert folder.publish(["best.pt"]) == [join(str(tmp_path / "model"), "best.pt")]
    assert folder.fetch("best.pt") == tmp_path / "model" / "best.pt"
    assert folder.fetch("missing.pt") is None
    assert local_file(tmp_path / "model" / "best.pt").read_bytes() == b"weights"


def test_published_files_reach_the_bucket_and_a_new_cache_fetches_them(
    s3_bucket, tmp_path, monkeypatch
):
    uri = f"{s3_bucket}/models/run-1"
    writer = OutputFolder(uri)
    writer.local_path("eval").mkdir()
    writer.local_path("best.pt").write_bytes(b"first")
    writer.local_path("eval/scores.json").write_text("{}")
    assert writer.publish(["best.pt"]) == [f"{uri}/best.pt"]
    assert writer.publish(["eval/scores.json"]) == [f"{uri}/eval/scores.json"]
    fs = fsspec.filesystem("s3", skip_instance_cache=True)
    assert fs.cat(f"{uri}/best.pt") == b"first"

    monkeypatch.setenv("PLAS_CACHE_DIR", str(tmp_path / "another-machine"))
    reader = OutputFolder(uri)
    assert reader.local != writer.local
    assert reader.fetch("best.pt").read_bytes() == b"first"
    assert reader.fetch("nothing-here.pt") is None

    fs.pipe(f"{uri}/best.pt", b"second")  # replaced by another run
    assert reader.fetch("best.pt").read_bytes() == b"second"
    assert local_file(f"{uri}/eval/scores.json").read_text() == "{}"
