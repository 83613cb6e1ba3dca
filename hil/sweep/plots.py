def write_plots(rows, plan, out):
    return out / "index.html", []
