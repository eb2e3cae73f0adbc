"""What every layer stands on: errors with one fix, registries, parameters as data, atomic files,
the content-keyed cache, plugins, progress, bounded JSON, staged folders, number formatting.
"""
