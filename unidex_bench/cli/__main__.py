"""``python -m unidex_bench.cli``."""

from unidex_bench.cli import main

raise SystemExit(main())
