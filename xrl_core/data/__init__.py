"""Episodes and datasets: the trajectory, the dataset container and its Parquet codec, filters,
summaries, Minari import and export, and the bundled assets and shipped results.
"""
