"""``python -m cdpr_cli``: the command line (:func:`cdpr_cli.cli.main`)."""

from cdpr_cli.cli import main

if __name__ == "__main__":  # pragma: no cover - exercised via `python -m cdpr_cli`
    main()
