"""`tlcbench serve`: any policy of the registry behind openpi's websocket wire, batching across its sessions.

    model.py    the served policy: one session per connection (its own queues and noise), batched calls
    server.py   the websocket server: metadata, /healthz, API key, size cap, the batch queue, inference thread

The simulators then carry no policy: `tlcbench run --policy openpi --url ws://HOST:PORT` on any number of workers
(or Ray actors) talks to one server per GPU. A tlcbench client uses the server's `tlcbench.episode/1` extension, so
each served episode is the in-process one; any openpi client gets openpi's LIBERO wire.
"""
