"""Benchmarks and developer code, installed beside the runtime package but apart from it.

Nothing in `keyregion` outside this package imports it (tests/test_architecture.py), so the
runtime never loads evaluation or training code. It runs from any install: every path comes
in as an argument, none is guessed from where the package sits.

- `runner`: the machine line, the console-script runner, step timing;
- `tables`: a table record written as Markdown, CSV and a plot, our figures beside the paper's;
- `paper`: the paper's Tables 1–3 on the synthetic setup (full or quick);
- `real`: the real-data checks, one named entry each, skipped when their data is missing;
- `reid`: the re-identification benchmark (simulator and uas-columbus);
- `knn`: identity k-NN at city scale, faiss's inverted lists against exact search, on simulated views;
- `training`: how the built-in CarNet's weights are made, from simulator renders alone.

The page generator of docs/BENCHMARKS.md is checkout-only and lives in `benchmarks/`.
"""
