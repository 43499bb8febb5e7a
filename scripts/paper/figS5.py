#!/usr/bin/env python
"""Paper figure S5: defocus sweep, parameters in _common.DEFOCUS_FIGURES["figS5"]."""

from _common import run_defocus_figure


def main(argv=None):
    return run_defocus_figure("figS5", argv)


if __name__ == "__main__":
    main()
