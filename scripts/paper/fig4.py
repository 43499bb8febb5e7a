#!/usr/bin/env python
"""Paper figure 4: defocus sweep, parameters in _common.DEFOCUS_FIGURES["fig4"]."""

from _common import run_defocus_figure


def main(argv=None):
    return run_defocus_figure("fig4", argv)


if __name__ == "__main__":
    main()
