"""The ``xrl`` command line: a thin layer over xrl_core."""
