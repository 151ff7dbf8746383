"""The built-in sensor plugins of dynfilter."""
