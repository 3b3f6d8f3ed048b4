"""The ``servoflow`` command: the only place that parses argv or prints. One ``*_cmd`` module per
subcommand; the other modules here are helpers only the commands use. Nothing outside this
package imports it."""
