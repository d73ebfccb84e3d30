"""How the outside talks to a running daemon: the control socket and sd_notify."""
