"""Shared plumbing of a stage: open the session, check the contract's tensor names, run."""
from __future__ import annotations

from typing import Dict, Sequence

import numpy as np

from ..bundle import Bundle, require_io
from ..errors import CranioError
from ..session import open_session


class Stage:
    key: str = ""
    inputs: Sequence[str] = ()
    outputs: Sequence[str] = ()

    def __init__(self, bundle: Bundle, num_threads: int = 1, key: str = "", session_cache=None):
        self.key = key or self.key
        self.spec = bundle.models[self.key]
        require_io(self.spec, self.inputs, self.outputs)
        self.session = open_session(bundle, self.key, num_threads, session_cache)  # run() is thread-safe in ORT

    def _run(self, feeds: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        try:
            values = self.session.run(list(self.outputs), feeds)
        except Exception as e:  # ORT's own exception classes; re-raise with the stage named
            shapes = {k: list(v.shape) for k, v in feeds.items()}
            raise CranioError(f"{self.key} ({self.spec.file}) failed on inputs {shapes}: {e}") from None
        return dict(zip(self.outputs, values))
