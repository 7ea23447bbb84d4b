"""``python -m maicbf_env``: the ``maicbf`` command line (``maicbf_env.cli``)."""

from maicbf_env.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
