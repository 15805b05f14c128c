"""Broken inputs and what each gets: a DataError naming the culprit."""
import logging

import numpy as np
import pytest
import torch

from rmm_torch.io import load_database
from rmm_torch import DataError, FaceDatabase, Scan
from rmm_torch.io import read_mesh, write_reference_layout
from rmm_torch.synthetic import make_database


@pytest.fixture
def layout(tmp_path):
    syn = make_database(None, identities=3, expressions=2, seed=1)
    db = syn.database
    root = tmp_path / "db"
    write_reference_layout(root, syn.truth, db.faces, db.names)
    return root, db


def _tlmk(path, names):
    lines = ["# header", f"{len(names)} landmarks:"]
    for nm in names:
        lines += [nm, "1 2 3"]
    path.write_text("\n".join(lines) + "\n")


def break_garbage(root, db):
    (root / "Id_1_Exp1.off").write_bytes(bytes(range(256)) * 4)
    return "Id_1_Exp1.off"


def break_truncated(root, db):
    p = root / "Id_2_Exp1.off"
    p.write_text(p.read_text()[:400])
    return "Id_2_Exp1.off"


def break_nan(root, db):
    p = root / "Id_1_Exp2.off"
    lines = p.read_text().splitlines()
    lines[5] = "nan 0 0"
    p.write_text("\n".join(lines) + "\n")
    return "Id_1_Exp2.off"


def break_vertex_count(root, db):
    from rmm_torch.io import write_mesh

    write_mesh(root / "Id_3_Exp1.off", np.zeros((10, 3)), np.array([[0, 1, 2]]))
    return "Id_3_Exp1.off"


def break_face_list(root, db):
    from rmm_torch.io import write_mesh

    faces = db.faces.numpy().copy()
    faces[0] = faces[0][::-1]
    write_mesh(root / "Id_3_Exp2.off", np.loadtxt(root / "Id_3_Exp2.off", skiprows=2, max_rows=576), faces)
    return "Id_3_Exp2.off"


def break_quads(root, db):
    (root / "Id_1_Exp1.off").write_text("OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    return "Id_1_Exp1.off"


def break_few_names(root, db):
    p = root / "FileCollection.txt"
    p.write_text("\n".join(p.read_text().splitlines()[:-1]) + "\n")
    return "FileCollection.txt"


def break_duplicate_names(root, db):
    p = root / "FileCollection.txt"
    lines = p.read_text().splitlines()
    lines[-1] = lines[-2]
    p.write_text("\n".join(lines) + "\n")
    return "listed more than once"


def break_absent_scan(root, db):
    (root / "Id_2_Exp2.off").unlink()
    (root / "CorrFileCollection.txt").write_text("Id_2_Exp2.off scan.off scan.tlmk\n")
    (root / "LmksAll_Indices.txt").write_text(" ".join(str(i) for i in range(13)))
    _tlmk(root / "scan.tlmk", ["Nose tip"])
    return "scan.off"


def break_absent_landmarks(root, db):
    (root / "Id_2_Exp2.off").rename(root / "scan.off")
    (root / "CorrFileCollection.txt").write_text("Id_2_Exp2.off scan.off scan.tlmk\n")
    (root / "LmksAll_Indices.txt").write_text(" ".join(str(i) for i in range(13)))
    return "scan.tlmk"


def break_unknown_landmark(root, db):
    (root / "Id_2_Exp2.off").rename(root / "scan.off")
    (root / "CorrFileCollection.txt").write_text("Id_2_Exp2.off scan.off scan.tlmk\n")
    (root / "LmksAll_Indices.txt").write_text(" ".join(str(i) for i in range(13)))
    _tlmk(root / "scan.tlmk", ["Nose tip", "Left ear lobe"])
    return "Left ear lobe"


def break_landmark_range(root, db):
    (root / "LmksAll_Indices.txt").write_text("1 2 99999")
    return "LmksAll_Indices.txt"


def break_empty_identity(root, db):
    (root / "Id_3_Exp1.off").unlink()
    (root / "Id_3_Exp2.off").unlink()
    return "Id_3_Exp*"


def break_empty_expression(root, db):
    for i in (1, 2, 3):
        (root / f"Id_{i}_Exp2.off").unlink()
    return "Id_*_Exp2"


def break_collection_absent(root, db):
    (root / "FileCollection.txt").unlink()
    return "FileCollection.txt"


def break_texcoords(root, db):
    (root / "TextureCoordinates.txt").write_text("0.1 0.2\n0.3 0.4\n")
    return "TextureCoordinates.txt"


def break_empty_file(root, db):
    (root / "Id_1_Exp1.off").write_text("")
    return "Id_1_Exp1.off"


CASES = [break_garbage, break_truncated, break_nan, break_vertex_count, break_face_list, break_quads,
         break_few_names, break_duplicate_names, break_absent_scan, break_absent_landmarks, break_unknown_landmark,
         break_landmark_range, break_empty_identity, break_empty_expression, break_collection_absent,
         break_texcoords, break_empty_file]


@pytest.mark.parametrize("breaker", CASES, ids=[c.__name__[6:] for c in CASES])
def test_broken_layout_gets_named_error(layout, breaker):
    root, db = layout
    culprit = breaker(root, db)
    with pytest.raises(DataError) as err:
        load_database(root)
    assert culprit in str(err.value)


def test_database_of_one_identity():
    with pytest.raises(DataError, match="at least 2 identities"):
        FaceDatabase(torch.zeros(1, 2, 3, 3) + 50, torch.ones(1, 2, dtype=torch.bool), torch.tensor([[0, 1, 2]]))


def test_scan_slot_also_registered(small_db):
    db = small_db.database
    with pytest.raises(DataError, match="also has a corrupt scan"):
        FaceDatabase(db.shapes, db.registered, db.faces, {(0, 0): Scan(torch.rand(5, 3))}, names=db.names)


def test_empty_scan():
    with pytest.raises(DataError, match="no vertices"):
        Scan(torch.zeros(0, 3), name="empty.off")


def test_wrong_units_warns(small_db, caplog):
    db = small_db.database
    with caplog.at_level(logging.WARNING):
        FaceDatabase(db.shapes / 1000, db.registered, db.faces, names=db.names)
    assert "millimetres" in caplog.text


def test_unsupported_mesh_format(tmp_path):
    (tmp_path / "a.stl").write_text("solid")
    with pytest.raises(DataError, match="unsupported"):
        read_mesh(tmp_path / "a.stl")
