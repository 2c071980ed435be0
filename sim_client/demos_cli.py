"""tail-demos (placeholder until its issue lands)."""
import sys


def main(argv=None) -> int:
    print("tail-demos: not yet implemented", file=sys.stderr)
    return 3


if __name__ == "__main__":
    sys.exit(main())
