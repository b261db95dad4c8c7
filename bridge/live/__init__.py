"""Live views of a running daemon that never touch the control loop's timing: the feed the loop writes
into (`feed`), the Foxglove WebSocket server (`foxglove_server`). docs/console.md."""
