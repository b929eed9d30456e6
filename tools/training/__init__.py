"""Training the learned compensators (the `train` extra: torch). `dataset` and `record` are
numpy only; `models`, `fit` and `export` import torch, and nothing outside tools/training
may import them (torch costs ~1 s and ~220 MiB: never in a daemon)."""
