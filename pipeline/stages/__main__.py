"""`python -m pipeline.stages <stage> [options]`: run one stage (what Make runs).

Ctrl-C and SIGTERM are caught from the first moment, before the heavy imports, so that an
interrupt at any time ends the stage with one line and its earlier outputs untouched.
"""

import importlib.util
import signal
import sys

USAGE = "usage: python -m pipeline.stages <stage> [--profile P] [--data FOLDER] [--set KEY=VALUE] [--help]"


def main() -> None:
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    name = sys.argv[1] if len(sys.argv) > 1 else ""
    if name in ("-h", "--help", "help"):
        from pipeline.reporting.listing import listing

        print(USAGE + "\n")
        sys.stdout.write(listing())
        return
    known = name.isidentifier() and not name.startswith("_")
    if not known or importlib.util.find_spec(f"pipeline.stages.{name}") is None:
        from pipeline.reporting.listing import stage_lines

        print(
            "\n".join([USAGE, f"no stage {name!r}; the stages:", *stage_lines()]), file=sys.stderr
        )
        sys.exit(2)
    try:
        stage = importlib.import_module(f"pipeline.stages.{name}")
    except KeyboardInterrupt:
        sys.exit(f"{name}: interrupted while starting; nothing was written")
    stage.main(sys.argv[2:])


if __name__ == "__main__":
    main()
