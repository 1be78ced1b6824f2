"""Rerun logging of formation runs (in-process, distributed, replayed) and its default layout."""
