"""Play a results directory in Meshcat (browser); Ctrl-C stops the server.

    python scripts/play.py results/walk [--static-html walk.html]
"""

import argparse

from bip_opt.viz import view_results

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("dir")
    ap.add_argument("--static-html", default=None)
    a = ap.parse_args()
    out = view_results(a.dir, static_html=a.static_html)
    if out:
        print(out)
