"""Benchmarks inside the installed package, so `kr-eval` and `make benchmark` run from any install.

- `runner`: the machine line, the console-script runner, step timing, splicing BENCHMARKS.md;
- `tables`: a table record written as Markdown, CSV and a plot, our figures beside the paper's;
- `paper`: the paper's Tables 1–3 on the synthetic setup (full or quick);
- `real`: the real-data checks, one named entry each, skipped when their data is missing;
- `reid`: the re-identification benchmark (simulator and uas-columbus);
- `docs`: the sections of docs/BENCHMARKS.md.
"""
