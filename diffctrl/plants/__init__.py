"""Plants: the true arm the controller acts on (analytic 2-DOF; MJX JAKA Zu 7)."""
