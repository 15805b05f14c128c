import numpy as np
import pytest
import torch

from rmm_torch.io import load_database, save_npz
from rmm_torch.io import atomic_directory, write_reference_layout

from conftest import EXAMPLE, needs_example


@needs_example
def test_reference_example_reads_exactly():
    db = load_database(EXAMPLE)
    assert tuple(db.shapes.shape) == (4, 3, 5996, 3)
    unregistered = {db.names[i][e] for i, e in (~db.registered).nonzero().tolist()}
    assert unregistered == {"Id_1_Exp2.off", "Id_2_Exp3.off", "Id_4_Exp2.off"}
    assert db.missing.sum() == 2 and db.corrupt.sum() == 1
    scan = db.scans[(3, 1)]
    assert scan.vertices.shape == (4704, 3)
    assert scan.landmarks.shape == (13, 3) and int(scan.present_landmarks.sum()) == 12
    assert not scan.present_landmarks[0]  # "Outer left eye corner" lies in the hole
    raw = np.loadtxt(EXAMPLE / "Id_3_Exp2.off", skiprows=2, max_rows=5996)
    assert np.array_equal(db.shapes[2, 1].numpy(), raw)
    assert db.landmark_indices.tolist()[:3] == [3973, 2319, 4889]
    assert db.texcoords.shape == (5996, 2)


def _layout(tmp_path, small_db, crlf=False):
    db = small_db.database
    write_reference_layout(tmp_path / "db", small_db.truth, db.faces, db.names)
    coll = tmp_path / "db" / "FileCollection.txt"
    if crlf:
        coll.write_bytes(coll.read_text().replace("\n", " # comment\r\n").encode())
    return tmp_path / "db"


def test_layout_round_trip_with_crlf_and_missing(tmp_path, small_db):
    root = _layout(tmp_path, small_db, crlf=True)
    (root / small_db.database.names[1][2]).unlink()
    db = load_database(root)
    assert not db.registered[1, 2] and int(db.registered.sum()) == 23
    assert torch.allclose(db.shapes[db.registered], small_db.truth[db.registered], atol=1e-6)


def test_layout_reads_in_parallel_into_float32_and_names_the_first_bad_file(tmp_path, small_db):
    from rmm_torch.errors import DataError

    root = _layout(tmp_path, small_db)
    serial = load_database(root, threads=1)
    parallel = load_database(root, threads=4, dtype="float32")
    assert parallel.shapes.dtype == torch.float32 and torch.equal(parallel.registered, serial.registered)
    assert torch.equal(parallel.shapes, serial.shapes.float())
    names = small_db.database.names
    for i, e in [(3, 1), (1, 2)]:  # two bad files: the error names the first in file (expression-major) order
        text = (root / names[i][e]).read_text().splitlines()
        (root / names[i][e]).write_text("\n".join(text[:-3]) + "\n")
    with pytest.raises(DataError, match=names[3][1]):
        load_database(root, threads=4)
    with pytest.raises(ValueError, match="float32"):
        load_database(root, dtype="float16")


def test_atomic_directory_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with atomic_directory(target) as tmp:
            (tmp / "a.txt").write_text("x")
            raise RuntimeError("boom")
    assert not target.exists() and list(tmp_path.iterdir()) == []


def test_atomic_write_streams_and_keeps_the_old_file_on_error(tmp_path):
    import os

    from rmm_torch.io import atomic_write

    path = tmp_path / "model.npz"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_write(path) as fh:
            fh.write(b"half a new file")
            raise RuntimeError("boom")
    assert path.read_bytes() == b"old" and list(tmp_path.iterdir()) == [path]
    with atomic_write(path) as fh:
        np.save(fh, np.arange(3))
    assert np.load(path).tolist() == [0, 1, 2]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_manifest_and_npz_round_trip(tmp_path, small_db):
    from rmm_torch.io import write_mesh

    db = small_db.database
    rows = ["identity,expression,shape,scan,landmarks"]
    for i in range(db.num_identities):
        for e in range(db.num_expressions):
            if db.registered[i, e]:
                write_mesh(tmp_path / f"s{i}_{e}.obj", db.shapes[i, e].numpy(), db.faces.numpy())
                rows.append(f"p{i},x{e},s{i}_{e}.obj,,")
    (tmp_path / "m.csv").write_text("\n".join(rows) + "\n")
    got = load_database(tmp_path / "m.csv")
    assert torch.equal(got.registered, db.registered)
    assert torch.allclose(got.shapes[got.registered], db.shapes[db.registered])
    save_npz(got, tmp_path / "db.npz")
    again = load_database(tmp_path / "db.npz")
    assert torch.equal(again.shapes[again.registered], got.shapes[got.registered]) and again.names == got.names
