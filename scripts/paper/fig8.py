#!/usr/bin/env python
"""Paper figure 8: defocus sweep, parameters in _common.DEFOCUS_FIGURES["fig8"]."""

from _common import run_defocus_figure


def main(argv=None):
    return run_defocus_figure("fig8", argv)


if __name__ == "__main__":
    main()
