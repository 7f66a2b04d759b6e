"""Figures of training runs, like the paper's Figures 4 to 7, and a summary table.

    python recipes/plot.py runs/ --out figures/            # every run.json below runs/
    python recipes/plot.py runs/crail_* runs/single_* --out figures/ --smooth 5 --band std

The figures and the summary are those of ``crail_torchrl.recipe.plots`` (its
docstring lists them); in Python, ``plot_runs(paths, out_dir)`` there.
"""
from crail_torchrl.recipe.plots import main

if __name__ == "__main__":
    main()
