"""The run registry (SQLite: runs, metrics, checkpoints, episodes, sweeps) and checkpoint folders.

store, folders, refs and sweeps are torch-free; checkpoints (load and save) imports torch, so
this package's __init__ imports nothing: `transfer runs` and `export` stay light.
"""
