# @package _global_
# Seconds-long: every stage reads conf/<stage>/smoke.yaml (short horizons, small data).
