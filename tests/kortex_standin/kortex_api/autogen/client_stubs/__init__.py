"""Stand-in package (see tests/kortex_standin/kortex_api/__init__.py)."""
