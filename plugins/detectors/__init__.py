"""The built-in detector plugins of dynfilter."""
