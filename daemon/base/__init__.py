"""What every layer of the daemon may use: the clock, latency statistics, rate limiting and
rate-limited logging, socket files. Standard library and numpy only."""
