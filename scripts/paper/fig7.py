#!/usr/bin/env python
"""Paper figure 7: defocus sweep, parameters in _common.DEFOCUS_FIGURES["fig7"]."""

from _common import run_defocus_figure


def main(argv=None):
    return run_defocus_figure("fig7", argv)


if __name__ == "__main__":
    main()
