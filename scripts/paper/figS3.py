#!/usr/bin/env python
"""Paper figure S3: defocus sweep, parameters in _common.DEFOCUS_FIGURES["figS3"]."""

from _common import run_defocus_figure


def main(argv=None):
    return run_defocus_figure("figS3", argv)


if __name__ == "__main__":
    main()
