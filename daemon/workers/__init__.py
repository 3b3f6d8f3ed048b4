"""Bus workers: the thread worker, the process worker and the fork server that starts the
processes."""
