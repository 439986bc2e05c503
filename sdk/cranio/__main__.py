"""python -m cranio: the same CLI as the `cranio` console script."""
from .cli import main

raise SystemExit(main())
