"""One bus driver per protocol family (on the vendor SDKs) and the serial port under them."""
