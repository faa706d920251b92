# @package _global_
# No logger: `logger=none` (or `~logger`) turns logging off.
logger: null
