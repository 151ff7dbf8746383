"""The built-in SLAM backend plugins of dynfilter."""
