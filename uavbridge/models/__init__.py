"""Pure, vectorised models of the paper: no sockets, clocks or logging in here."""
