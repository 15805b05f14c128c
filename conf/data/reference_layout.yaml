# A database in the original RMM tool's folder format (no ground truth).
kind: reference_layout
root: ???
collection: FileCollection.txt
corrupt_collection: CorrFileCollection.txt
landmarks: LmksAll_Indices.txt
texcoords: TextureCoordinates.txt
