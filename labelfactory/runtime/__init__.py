"""Runtime: stage contract, DAG planning, executors (serial / dask.distributed), progress."""
