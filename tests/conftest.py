"""Test configuration. Hypothesis runs derandomized by default, so `make test` and CI see the
same examples every time (a red CI must mean a real regression); `HYPOTHESIS_PROFILE=explore`
searches with fresh random examples and more of them, to find new failures locally."""

from __future__ import annotations

import os

from hypothesis import settings

settings.register_profile("repeatable", derandomize=True, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))
