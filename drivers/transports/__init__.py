"""One handler module per link URL scheme (see drivers/link.py: SCHEMES). Each module's header comment
gives its URL grammar."""
