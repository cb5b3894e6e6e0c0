"""Readers of public RGB-D datasets (ScanNet, Replica renders, TUM RGB-D) and their ground truth,
converted to the project's bags and labelled meshes (`jointfusion convert`, `convert-gt`)."""
