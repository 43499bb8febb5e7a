#!/usr/bin/env python
"""Paper figure S7: defocus sweep, parameters in _common.DEFOCUS_FIGURES["figS7"]."""

from _common import run_defocus_figure


def main(argv=None):
    return run_defocus_figure("figS7", argv)


if __name__ == "__main__":
    main()
