"""Readers and writers: meshes, the original tool's folder layout, manifests, npz."""
from .atomic import atomic_directory, atomic_write, atomic_write_bytes
from .manifest import load_manifest, load_npz, save_npz
from .mesh import read_mesh, write_mesh
from .reference_layout import (load_reference_layout, read_file_collection, read_tlmk, write_file_collection,
                               write_reference_layout, write_shapes)

__all__ = ["atomic_directory", "atomic_write", "atomic_write_bytes", "load_manifest", "load_npz", "save_npz", "read_mesh",
           "write_mesh", "load_reference_layout", "read_file_collection", "read_tlmk", "write_file_collection",
           "write_reference_layout", "write_shapes"]
