"""The pipeline benchmark (latency and capacity); the same as ``margsuit bench``."""

import argparse
import sys

from margsuit.server.pipeline import bench


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    bench.add_arguments(parser)
    return bench.main(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
