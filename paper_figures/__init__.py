"""Scripts that regenerate the paper's figures and tables from youla_ref.

One module per figure (``figNN_<topic>.py``), each with ``run(scale, out_dir,
plot_only, cache) -> list[Path]`` and a ``main()``; all share :mod:`paper_figures.style`.
The one command is ``python -m paper_figures [names...] [--scale quick|paper]
[--plot-only] [--out DIR] [--cache DIR]``; its registry lives in :mod:`paper_figures.__main__`.
"""
