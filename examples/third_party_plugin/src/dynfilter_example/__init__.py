"""Example dynfilter plugins (a detector and a backend) living in their own distribution."""
