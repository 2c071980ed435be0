"""tail-serve's process: the server, its command line, handing freed memory back."""
