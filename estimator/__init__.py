"""Estimation on the robot: the navigation filter (``nav_filter``, filterpy's textbook
symbols) and the followed robot's state predictor (``leader_predictor``)."""
