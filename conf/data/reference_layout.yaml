# A database in the original RMM tool's folder format (no ground truth).
defaults:
  - data_schema
  - _self_
kind: reference_layout
root: null  # the database folder: data.root=...
collection: FileCollection.txt
corrupt_collection: CorrFileCollection.txt
landmarks: LmksAll_Indices.txt
texcoords: TextureCoordinates.txt
