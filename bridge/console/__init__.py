"""`armbridge console`: the operator's console in the browser (armbridge.console.server, the page in
static/; docs/console.md)."""
