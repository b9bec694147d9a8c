"""Static-analysis shim: pyright resolves ``superfusion.*`` through these links
to the top-level component folders (the same mapping as pyproject.toml's
``[tool.setuptools.package-dir]``, which static tools do not read). Not installed."""
