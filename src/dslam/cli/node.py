"""`dslam server` and `dslam agent`: the two roles of the multi-robot system, one process each.

``dslam server --listen tcp/127.0.0.1:PORT --out DIR [--expect-robots K]``
    The map server (:mod:`dslam.server.node`): place-code index, loop candidates, images on
    request, the pose CNN on each pair, the robust pose graph; writes the merged trajectories,
    loops, traffic and a summary into DIR when every expected robot has finished (or on Ctrl-C).

    The server keeps its state in ``DIR/server.sqlite``; started again on the same DIR it
    resumes where it stopped (``--fresh`` starts over).

``dslam agent --robot ID --sequence DIR --connect tcp/127.0.0.1:PORT [--out DIR] [--serve ...]``
    One robot (:mod:`dslam.agent`): the 4-thread pipeline over its camera, odometry every frame,
    a place code every N frames, images when the server asks. ``--serve`` runs the server inside
    this agent (a robot acting as the central agent): it listens on ``--listen`` as well. A
    restarted agent asks the server where it stopped and carries on from there.

``dslam agent --team R0 R1 R2 --robot ID --listen tcp/HOST:PORT --connect ENDPOINT ... --sequence DIR``
    One robot of a team without a dedicated server (:mod:`dslam.team`): this process runs a Zenoh
    router on ``--listen`` connected to the other robots' routers (``--connect``); the team elects
    a map host (the first alive robot in ``--team`` order, with a majority alive) which runs the
    server in its process, the next robot keeps a copy of its store and takes over when the host
    is silent for ``--team-timeout`` seconds. The host's outputs go to ``OUT/team/host``.

``dslam credentials --robots R0 R1 ... --out DIR [--tls [--tls-host HOST ...]]``
    Throwaway credentials (:mod:`dslam.comm.auth`): ``server.json`` + ``users.txt`` for
    ``dslam server --credentials``, ``<robot>.json`` for ``dslam agent --credentials``; with
    ``--tls`` also a CA and a server certificate, used on ``tls/HOST:PORT`` endpoints.

``dslam credentials --team R0 R1 R2 [--observer NAME ...] --out DIR [--tls-host HOST ...]``
    A team's credentials (:mod:`dslam.comm.team_auth`): a throwaway CA, one certificate per robot
    (and observer), ``<robot>.json`` for ``dslam agent --team ... --credentials`` (mutual TLS on
    ``tls/`` endpoints, the team's access control on every robot's router).

``dslam router --listen ENDPOINT ... [--connect ENDPOINT ...]``
    A Zenoh router (Zenoh's own router mode, a session of this process) between robots, servers
    and other routers, e.g. one per site of a multi-machine deployment (docs/team.md).

Zenoh runs with explicit endpoints only: multicast and gossip scouting are off.
"""
from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path

from dslam.comm.policy import CodeGateConfig
from dslam.vo import DEFAULT_REFINE_ABOVE_DEG, POSENET_REFINE_ABOVE_DEG, default_refine_above_deg

_GATE = CodeGateConfig()  # the robots' defaults (--code-distance, --code-rotation)


def _endpoint_list(values: list[str] | None) -> tuple[str, ...]:
    return tuple(values or ())


def _add_server_options(parser: argparse.ArgumentParser, listen_required: bool) -> None:
    parser.add_argument("--listen", action="append", required=listen_required, metavar="ENDPOINT",
                        help="Zenoh endpoint to accept robots on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--expect-robots", type=int, metavar="K",
                        help="finish when K robots have finished (default: run until Ctrl-C)")
    parser.add_argument("--pose-model", type=Path, help="pose-net file for the relative poses (default: the shipped weights)")
    parser.add_argument("--image-format", choices=("jpeg", "webp"), default="webp", help="image encoding asked of the robots (default webp)")
    parser.add_argument("--image-quality", type=int, default=20,
                        help="image quality asked of the robots, 1-100 (default 20: WebP 20 verifies loops as uncompressed "
                             "images do, benchmarks/bench_loop_images.py)")
    parser.add_argument("--timeout", type=float, help="give up after this many seconds and write what there is")
    parser.add_argument("--anchor", help="robot whose origin is the common frame (default: the first robot heard from)")
    parser.add_argument("--fresh", action="store_true",
                        help="start a new map even if the output folder holds a stored one (default: resume from it)")
    parser.add_argument("--no-store", action="store_true", help="keep the state in memory only (no server.sqlite, no resume)")
    parser.add_argument("--no-depth", action="store_true",
                        help="verify loops with the pose net alone (default: refine each loop by direct alignment with "
                             "the depth net's depth and check it photometrically, for robots that sent their camera; "
                             "docs/server.md)")
    parser.add_argument("--no-heap-tuning", action="store_true",
                        help="leave glibc's allocator as it is (default: fixed mmap threshold, 2 arenas, malloc_trim "
                             "every 10 s, which keep the resident memory near what the server holds; docs/reliability.md)")
    parser.add_argument("--heap-mmap-threshold", type=int, default=256 * 1024, metavar="BYTES",
                        help="with the heap tuning: blocks from this size up are mapped on their own and returned "
                             "when freed (default 262144, HeapConfig's)")
    parser.add_argument("--loops", choices=("process", "thread", "inline"), default="process",
                        help="where loop verification and pose-graph optimisation run: process (default: a worker thread, "
                             "the optimisation in a child process, so ingestion never waits), thread (a worker thread only; "
                             "GTSAM holds the GIL), inline (on the thread that takes the messages, deterministic)")
    parser.add_argument("--ack-interval", type=float, default=0.5, metavar="S",
                        help="acknowledge each robot at most every S seconds, sooner after 20 messages (default 0.5; "
                             "0: at every batch)")
    parser.add_argument("--map-updates", choices=("delta", "full"), default="delta",
                        help="delta (default): tell each robot only the keyframes that are new or moved beyond the "
                             "tolerance (MapDelta, wire version 3); full: every keyframe pose every time (MapUpdate, "
                             "for robots that read wire version 1 only)")
    parser.add_argument("--map-interval", type=float, default=2.0, metavar="S",
                        help="at most one map message per robot every S seconds, the latest map (default 2; 0: after "
                             "every optimisation)")
    parser.add_argument("--map-tolerance", type=float, nargs=2, default=(0.05, 0.1), metavar=("M", "DEG"),
                        help="a keyframe the robot holds is sent again when it moved more than M metres or turned more "
                             "than DEG degrees (default 0.05 0.1)")
    parser.add_argument("--rerun", type=Path, metavar="FILE.rrd",
                        help="record the map live to this Rerun file (trajectories, keyframes, loops, images, traffic; "
                             "open it with 'rerun FILE.rrd'; docs/live.md)")
    parser.add_argument("--rerun-serve", type=int, nargs="?", const=9876, metavar="PORT",
                        help="serve the live map to Rerun viewers on 127.0.0.1:PORT only (default port 9876; view with "
                             "'rerun rerun+http://127.0.0.1:PORT/proxy')")
    parser.add_argument("--rerun-interval", type=float, default=5.0, metavar="S",
                        help="with --rerun / --rerun-serve: log the map, traffic, counts and the latest images at most "
                             "every S seconds (default 5; 2 refreshes the view more often for about twice the cost, "
                             "docs/live.md)")


def register(subparsers) -> None:
    server = subparsers.add_parser("server", help="run the map server (merges the robots' trajectories)",
                                   description="Run the map server: it finds where the robots' paths meet, "
                                               "asks for the two images, estimates the relative pose with the pose "
                                               "CNN and merges the trajectories in a robust pose graph.")
    _add_server_options(server, listen_required=True)
    server.add_argument("--depth-model", type=Path,
                        help="depth-net file of the loop verification (default: the shipped one, the robots' depth net)")
    server.add_argument("--connect", action="append", metavar="ENDPOINT", help="also connect to this endpoint (repeatable)")
    server.add_argument("--mode", choices=("peer", "client", "router"), default="peer", help="Zenoh mode (default peer)")
    server.add_argument("--out", required=True, type=Path,
                        help="output folder (merged trajectories, loops, traffic, summary, and the store server.sqlite)")
    server.add_argument("--credentials", type=Path, metavar="FILE",
                        help="server credentials (server.json of 'dslam credentials'): only robots in its dictionary may "
                             "join, each publishing under its own id only")
    server.add_argument("--behind-router", action="store_true",
                        help="with --credentials: reach the robots through the routers in --connect (dslam router "
                             "--credentials, which hold the per-robot access control); the server only logs in to them, "
                             "and --listen must be loopback (docs/team.md)")
    server.set_defaults(func=run_server)

    agent = subparsers.add_parser("agent", help="run one robot (VO + place codes over Zenoh)",
                                  description="Run one robot: the per-robot pipeline over a KITTI-layout sequence, "
                                              "publishing its odometry in batches of a few frames and a place code whenever it has moved on "
                                              f"({_GATE.min_distance_m:g} m or {_GATE.min_rotation_deg:g} degrees by default), "
                                              "serving images when the server asks.")
    agent.add_argument("--robot", required=True, help="robot id ([a-z0-9_-], at most 32 characters)")
    agent.add_argument("--sequence", required=True, type=Path, help="the robot's camera: a KITTI-layout sequence folder")
    agent.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help="server endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; required unless --serve)")
    agent.add_argument("--mode", choices=("peer", "client"), default="peer", help="Zenoh mode (default peer)")
    agent.add_argument("--out", type=Path, help="write the robot's trajectory, codes, pipeline report and traffic here")
    agent.add_argument("--fps", type=float, default=20.0, help="camera rate (default 20)")
    agent.add_argument("--offline", action="store_true", help="run as fast as possible instead of at the camera rate")
    agent.add_argument("--frames", type=int, help="frames to run (default: the whole sequence)")
    agent.add_argument("--encoder", choices=("light_vgg", "vgg16_conv5"), default="light_vgg", help="place encoder (default light_vgg)")
    agent.add_argument("--precision", choices=("int8", "fp32"), default="int8", help="CNN precision (default int8)")
    agent.add_argument("--backend", choices=("onnxruntime", "torch"), default="onnxruntime",
                       help="how the CNNs run (default onnxruntime; torch runs fp32 only)")
    agent.add_argument("--place-model", type=Path, help="NetVLAD model file (default: the shipped one)")
    agent.add_argument("--n", type=int, dest="fixed_n", help="fixed NetVLAD period N (default: chosen online, eqs. 2-4)")
    agent.add_argument("--refine-rotation", type=float, default=None, metavar="DEG",
                       help="estimate a motion again on a de-rotated image when it turns more than DEG degrees "
                            f"(default {DEFAULT_REFINE_ABOVE_DEG:g} with --vo keyframe, {POSENET_REFINE_ABOVE_DEG:g} with --vo posenet, "
                            "as dslam vo run)")
    agent.add_argument("--no-refine", action="store_true", help="no de-rotation refinement of the pose CNN's answers")
    agent.add_argument("--vo", choices=("keyframe", "posenet"), default="keyframe",
                       help="keyframe: every frame tracked against a keyframe by direct alignment with the depth net's "
                            "depth (default, as dslam vo run); posenet: the pose net alone, for comparison")
    agent.add_argument("--depth-model", type=Path, help="depth net of the keyframe VO (default: the shipped one)")
    agent.add_argument("--camera-height", default="auto", metavar="M|auto|none",
                       help="--vo keyframe: " + "the camera's height above the road in metres, for the keyframe VO's metric scale from the road plane (docs/vo.md, 'Metric scale from the road'): auto (default) takes what the sequence states (dslam sim writes it; other layouts state none and run without), none turns it off; 1.65 on KITTI's car")
    agent.add_argument("--code", choices=("float16", "int8"), default="int8",
                       help="place-code encoding on the wire (default int8, 166 bytes; float16 290 bytes)")
    agent.add_argument("--code-distance", type=float, default=_GATE.min_distance_m, metavar="M",
                       help="send a place code only after moving M metres since the last code sent "
                            f"(default {_GATE.min_distance_m:g}; 0 with --code-rotation 0: every code)")
    agent.add_argument("--code-rotation", type=float, default=_GATE.min_rotation_deg, metavar="DEG",
                       help=f"... or turning DEG degrees (default {_GATE.min_rotation_deg:g})")
    agent.add_argument("--odom-batch", type=int, default=10, metavar="FRAMES",
                       help="odometry of up to FRAMES frames (and 0.5 s) per message (default 10; 1: one message a frame)")
    agent.add_argument("--odometry", choices=("int16", "float32"), default="int16",
                       help="motions of an odometry batch on the wire: int16 steps of 0.5 mm / 1e-5 rad with the rounding "
                            "fed forward (default, wire version 5: 158 bytes for 10 frames), or float32 (329 bytes; for "
                            "servers that read versions 1-4 only)")
    agent.add_argument("--allow-random-weights", action="store_true", help="run without trained weights (timing runs only)")
    agent.add_argument("--release-timeout", type=float, default=120.0,
                       help="seconds to wait for the server's release after the last frame (default 120)")
    agent.add_argument("--credentials", type=Path, metavar="FILE",
                       help="this robot's credentials (<robot>.json of 'dslam credentials'); its user must be --robot")
    agent.add_argument("--resend-after", type=float, default=3.0,
                       help="resend messages not acknowledged after this many seconds (default 3)")
    agent.add_argument("--server-wait", type=float, default=30.0,
                       help="seconds to wait for the server at start (default 30)")
    agent.add_argument("--serve", action="store_true", help="also run the server in this process (a robot as the central agent)")
    agent.add_argument("--team", nargs="+", metavar="ID",
                       help="the robots of a team without a dedicated server, in election order (this robot among them): "
                            "this process runs a Zenoh router on --listen connected to --connect (the other robots' "
                            "routers), and hosts the map when elected (docs/team.md)")
    agent.add_argument("--team-timeout", type=float, default=2.0, metavar="S",
                       help="with --team: a robot not heard for S seconds is lost; the host's standby takes over after "
                            "S seconds of silence (default 2)")
    agent.add_argument("--team-quorum", type=int, metavar="K",
                       help="with --team: robots that must be alive for a host (default: a majority of the team)")
    agent.add_argument("--server-out", type=Path, help="with --serve: the server's output folder (default OUT/server)")
    _add_server_options(agent, listen_required=False)
    agent.set_defaults(func=run_agent)

    router = subparsers.add_parser("router", help="run a Zenoh router (Zenoh's own router mode) between robots and servers",
                                   description="Run a Zenoh router in this process (a session in Zenoh's router mode, "
                                               "the distributed engine; no zenohd needed): robots, servers and other "
                                               "routers connect to its --listen endpoints, it connects to --connect. "
                                               "Multicast and gossip scouting stay off. Until Ctrl-C or SIGTERM.")
    router.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                        help="endpoint to accept sessions and routers on, e.g. tcp/10.0.0.1:7447 (repeatable)")
    router.add_argument("--connect", action="append", metavar="ENDPOINT", help="another router to connect to (repeatable)")
    router.add_argument("--ready-file", type=Path, help="write this file once the router is up (for scripts)")
    router.add_argument("--credentials", type=Path, metavar="FILE",
                        help="the server's credentials (server.json of 'dslam credentials'): robots log in to this "
                             "router with their own passwords and may publish only under their own id, as at the "
                             "server; the server and other routers log in with the server's user (docs/team.md)")
    router.set_defaults(func=run_router)

    creds = subparsers.add_parser("credentials", help="generate throwaway credentials for a server and its robots",
                                  description="Write random user/password credentials: server.json and users.txt for "
                                              "'dslam server --credentials', one ROBOT.json per robot for 'dslam agent "
                                              "--credentials' (files readable by their owner only). For demos and tests; "
                                              "see the README for real deployments.")
    who = creds.add_mutually_exclusive_group(required=True)
    who.add_argument("--robots", nargs="+", metavar="ID", help="robot ids ([a-z0-9_-], at most 32 characters)")
    who.add_argument("--team", nargs="+", metavar="ID",
                     help="instead of --robots: the members of a team without a server (dslam agent --team): a "
                          "throwaway CA and one certificate per member for mutual TLS, and the team's access control "
                          "(docs/team.md); --tls-host names where the robots' routers are reached")
    creds.add_argument("--observer", action="append", default=[], metavar="NAME",
                       help="with --team: a certificate for a process that may watch the team's statuses and maps "
                            "only (repeatable)")
    creds.add_argument("--out", required=True, type=Path, help="folder for the credential files")
    creds.add_argument("--tls", action="store_true",
                       help="also make a throwaway CA and a server certificate (openssl) for tls/HOST:PORT endpoints: "
                            "encrypted links, robots check the server")
    creds.add_argument("--tls-host", action="append", metavar="HOST",
                       help="with --tls: an IP address or DNS name the robots connect to (repeatable; "
                            "default 127.0.0.1 and localhost)")
    creds.set_defaults(func=run_credentials)


def _auth_settings(path: Path | None, role: str, robot: str | None = None,
                   endpoints: tuple[str, ...] = ()) -> dict[str, str]:
    """Zenoh settings of the credentials in ``path`` (none without a file); ``endpoints``: the
    process's listen (server) or connect (robot) endpoints, checked against the credentials'
    TLS files (a ``tls/`` endpoint needs them, TLS files need a ``tls/`` endpoint)."""
    tls_endpoints = [endpoint for endpoint in endpoints if endpoint.startswith("tls/")]
    option = "--listen" if role == "server" else "--connect"
    if path is None:
        if tls_endpoints:
            raise ValueError(f"{option} {tls_endpoints[0]} needs --credentials with TLS files "
                             "(made by 'dslam credentials --tls')")
        return {}
    from dslam.comm.auth import load_credentials, transport_settings

    credentials = load_credentials(path)
    if credentials.role != role:
        raise ValueError(f"--credentials {path}: these are {credentials.role} credentials, this is a {role}")
    if robot is not None and credentials.user != robot:
        raise ValueError(f"--credentials {path}: they log in as {credentials.user!r}, but --robot is {robot!r}")
    if tls_endpoints and credentials.tls is None:
        raise ValueError(f"{option} {tls_endpoints[0]}: --credentials {path} hold no TLS files "
                         "(make them with 'dslam credentials --tls')")
    if credentials.tls is not None and endpoints and not tls_endpoints:
        raise ValueError(f"--credentials {path} carry TLS files, but no {option} endpoint is tls/HOST:PORT "
                         f"({', '.join(endpoints)}): the link would not be encrypted")
    return transport_settings(credentials)


def _server_node(args: argparse.Namespace, transport, out: Path, replication=None, expect_robots: int | None = None):
    from dslam.comm import ImageFormat
    from dslam.comm.mapview import MapDeltaConfig
    from dslam.comm.policy import AckPacerConfig
    from dslam.server.heap import HeapConfig
    from dslam.server.loops import LoopWorkerConfig
    from dslam.server.mapfeed import MapFeedConfig
    from dslam.server.merge import ServerConfig
    from dslam.server.node import STORE_FILE, ServerNode, ServerNodeConfig, pose_cnn_estimator
    from dslam.server.rerun_log import RerunConfig

    if not 1 <= args.image_quality <= 100:
        raise ValueError(f"--image-quality must be in 1..100, got {args.image_quality}")
    rerun = None
    if args.rerun is not None or args.rerun_serve is not None:
        rerun = RerunConfig(path=args.rerun, serve_port=args.rerun_serve, interval_s=args.rerun_interval)
    if args.fresh:
        for suffix in ("", "-wal", "-shm"):
            (out / (STORE_FILE + suffix)).unlink(missing_ok=True)
    config = ServerNodeConfig(transport=transport, out_dir=out,
                              expect_robots=args.expect_robots if expect_robots is None else expect_robots,
                              server=ServerConfig(anchor=args.anchor), store=not args.no_store,
                              image_format=ImageFormat.WEBP if args.image_format == "webp" else ImageFormat.JPEG,
                              image_quality=args.image_quality, loops=LoopWorkerConfig(mode=args.loops),
                              heap=HeapConfig(enabled=not args.no_heap_tuning, mmap_threshold=args.heap_mmap_threshold),
                              acks=AckPacerConfig(min_interval_s=args.ack_interval,
                                                  max_messages=20 if args.ack_interval > 0 else 1),
                              map_updates=MapFeedConfig(deltas=args.map_updates == "delta", min_interval_s=args.map_interval,
                                                        delta=MapDeltaConfig(tolerance_m=args.map_tolerance[0],
                                                                             tolerance_deg=args.map_tolerance[1])),
                              rerun=rerun)
    depth_loader = None
    if not args.no_depth:
        from dslam.vo.direct import SHIPPED_DEPTH_WEIGHTS, DirectRefiner

        depth_model = args.depth_model
        if not Path(depth_model or SHIPPED_DEPTH_WEIGHTS).is_file():  # checked now, loaded once a robot joins
            raise ValueError(f"no depth net at {depth_model or SHIPPED_DEPTH_WEIGHTS} for the loop verification "
                             "(pass --depth-model, or --no-depth to verify with the pose net alone)")

        def depth_loader(camera):
            return DirectRefiner.load(camera, depth_model).depth

    return ServerNode(config, pose_cnn_estimator(args.pose_model), depth_loader=depth_loader, replication=replication)


def run_credentials(args: argparse.Namespace) -> int:
    from dslam.comm.auth import DEFAULT_TLS_HOSTS, TlsUnavailableError, generate_credentials

    if args.team:
        from dslam.comm.team_auth import generate_team_credentials

        try:
            paths = generate_team_credentials(args.out, args.team, observers=args.observer,
                                              hosts=tuple(args.tls_host) if args.tls_host else DEFAULT_TLS_HOSTS)
        except TlsUnavailableError as err:
            raise ValueError(f"--team: {err}") from None
        print(json.dumps({name: str(path) for name, path in paths.items()}, indent=1))
        return 0
    if args.observer:
        raise ValueError("--observer needs --team")
    if args.tls_host and not args.tls:
        raise ValueError("--tls-host needs --tls")
    try:
        paths = generate_credentials(args.out, args.robots,
                                     tls_hosts=(tuple(args.tls_host) if args.tls_host else DEFAULT_TLS_HOSTS) if args.tls else None)
    except TlsUnavailableError as err:
        raise ValueError(f"--tls: {err}") from None
    print(json.dumps({name: str(path) for name, path in paths.items()}, indent=1))
    return 0


def run_router(args: argparse.Namespace) -> int:
    import signal

    from dslam.team import TeamRouter

    extra: dict[str, str] = {}
    secrets_dir = None
    if args.credentials is not None:
        import tempfile

        from dslam.comm.auth import load_credentials, router_settings

        _auth_settings(args.credentials, "server", endpoints=_endpoint_list(args.listen))  # the same checks as a server's
        secrets_dir = tempfile.TemporaryDirectory(prefix="dslam-router-")
        extra = router_settings(load_credentials(args.credentials), secrets_dir.name)
    elif any(endpoint.startswith("tls/") for endpoint in args.listen):
        raise ValueError(f"--listen {args.listen[0]}: a tls/ endpoint needs --credentials with TLS files")
    router = TeamRouter(_endpoint_list(args.listen), _endpoint_list(args.connect), extra=extra)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"dslam router: listening on {', '.join(args.listen)}; connected to {', '.join(args.connect or []) or 'nothing'}",
          flush=True)
    if args.ready_file is not None:
        args.ready_file.write_text(router.transport.zid)
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        router.close()
        if secrets_dir is not None:
            secrets_dir.cleanup()
    return 0


def run_server(args: argparse.Namespace) -> int:
    from dslam.comm.transport import TransportConfig

    if args.behind_router:
        if args.credentials is None or not args.connect:
            raise ValueError("--behind-router needs --credentials (the server's) and --connect (its routers)")
        exposed = [e for e in _endpoint_list(args.listen) if not e.split("/", 1)[1].startswith(("127.", "localhost"))]
        if exposed:
            raise ValueError(f"--behind-router: --listen {exposed[0]} is not loopback; behind routers the server has no "
                             "access control of its own, so it may listen on 127.0.0.1 only")
        from dslam.comm.auth import load_credentials, login_settings

        credentials = load_credentials(args.credentials)
        if credentials.role != "server":
            raise ValueError(f"--credentials {args.credentials}: these are {credentials.role} credentials, this is a server")
        extra = login_settings(credentials)
    else:
        extra = _auth_settings(args.credentials, "server", endpoints=_endpoint_list(args.listen))
    transport = TransportConfig(mode=args.mode, listen=_endpoint_list(args.listen), connect=_endpoint_list(args.connect),
                                extra=extra)
    node = _server_node(args, transport, args.out)
    if node.rerun is not None:
        where = [f"recording to {args.rerun} (open it with: rerun {args.rerun})"] if args.rerun else []
        if node.rerun.uri:
            where.append(f"serving on {node.rerun.uri} (view with: rerun {node.rerun.uri})")
        print(f"dslam server: Rerun live view: {'; '.join(where)}", flush=True)
    print(f"dslam server: listening on {', '.join(transport.listen)}; outputs in {args.out}", flush=True)
    try:
        summary = node.run(timeout_s=args.timeout)
    except KeyboardInterrupt:
        node.stop()
        summary = node.write_outputs()
    print(json.dumps({k: summary[k] for k in ("robots", "codes", "candidates", "inter_robot_loops_verified",
                                              "inter_robot_loops_rejected", "joined", "restored")}, default=str))
    return 0


def run_agent(args: argparse.Namespace) -> int:
    from dslam.comm.transport import TransportConfig

    if args.team:
        return _run_team_agent(args)
    if not args.serve and not args.connect:
        raise ValueError("--connect is required (the server's endpoint), unless --serve runs the server here")
    if args.serve and not args.listen:
        raise ValueError("--serve needs --listen (where the other robots connect)")
    server_thread = node = None
    if args.serve:
        out = args.server_out or (args.out or Path("agent_out")) / "server"
        server_transport = TransportConfig(mode="peer", listen=_endpoint_list(args.listen))  # in-process: no login
        node = _server_node(args, server_transport, out)
        server_thread = threading.Thread(target=node.run, kwargs={"timeout_s": args.timeout}, name="server", daemon=True)
        server_thread.start()
        connect = tuple(endpoint for endpoint in _endpoint_list(args.listen))
    else:
        connect = _endpoint_list(args.connect)
    transport = TransportConfig(mode=args.mode, connect=connect,
                                extra=_auth_settings(args.credentials, "robot", args.robot, endpoints=connect))
    summary = _agent(args, transport).run()
    if server_thread is not None:
        server_thread.join(timeout=args.release_timeout)
    return _print_agent(summary)


def _agent(args: argparse.Namespace, transport):
    from dslam.agent import Agent, AgentConfig
    from dslam.comm import CodeEncoding
    from dslam.comm.policy import CodeGateConfig, OdometryBatcherConfig
    from dslam.vo.robot import parse_camera_height

    config = AgentConfig(
        robot=args.robot, sequence=args.sequence,
        transport=transport,
        resend_after_s=args.resend_after, server_wait_s=args.server_wait,
        fps=args.fps, realtime=not args.offline, frames=args.frames, encoder=args.encoder, backend=args.backend,
        precision=args.precision, pose_model=args.pose_model, place_model=args.place_model,
        allow_random_weights=args.allow_random_weights, fixed_n=args.fixed_n,
        code_encoding=CodeEncoding.INT8 if args.code == "int8" else CodeEncoding.FLOAT16,
        code_gate=CodeGateConfig(min_distance_m=args.code_distance, min_rotation_deg=args.code_rotation),
        odometry_batch=OdometryBatcherConfig(max_frames=args.odom_batch), odometry_encoding=args.odometry,
        release_timeout_s=args.release_timeout, out_dir=args.out,
        refine_above_deg=None if args.no_refine else (default_refine_above_deg(args.vo) if args.refine_rotation is None
                                                      else args.refine_rotation),
        vo=args.vo,
        depth_model=args.depth_model,
        camera_height=parse_camera_height(args.camera_height),
    )
    return Agent(config)


def _run_team_agent(args: argparse.Namespace) -> int:
    """``dslam agent --team ...``: router, team member, agent (module docstring)."""
    from dslam.comm.transport import TransportConfig
    from dslam.team import TeamConfig, TeamMember, TeamRouter

    if args.serve:
        raise ValueError("--team and --serve exclude each other: in a team the elected robot hosts the map")
    if args.fresh:
        raise ValueError("--team and --fresh exclude each other: a team's first host always starts a new map, and a "
                         "standby taking over must keep its copy")
    if not args.listen:
        raise ValueError("--team needs --listen: the endpoint of this robot's router (the other robots connect to it)")
    if args.robot not in args.team:
        raise ValueError(f"--robot {args.robot} is not in --team {' '.join(args.team)}")
    out = args.out or Path("agent_out")
    team = TeamConfig(robot=args.robot, members=tuple(args.team), out_dir=out / "team", timeout_s=args.team_timeout,
                      quorum=args.team_quorum)
    router_extra, local_extra = _team_auth_settings(args.credentials, args.robot, team.members,
                                                    _endpoint_list(args.listen) + _endpoint_list(args.connect))
    router = TeamRouter(_endpoint_list(args.listen), _endpoint_list(args.connect), extra=router_extra)
    local = TransportConfig(mode="client", connect=(router.local_endpoint,), extra=local_extra)
    expect = args.expect_robots if args.expect_robots is not None else len(team.members)
    if args.anchor is None:
        args.anchor = team.members[0]  # every host of the team uses the same common frame

    def make_node(out_dir: Path, transport: TransportConfig, replication):
        return _server_node(args, transport, out_dir, replication=replication, expect_robots=expect)

    agent = _agent(args, local)
    member = TeamMember(team, local, make_node, on_new_host=agent.on_new_host).start()
    try:
        summary = agent.run()
    finally:
        member.stop(host_wait_s=args.release_timeout)
        router.close()
    return _print_agent(summary)


def _team_auth_settings(path: Path | None, robot: str, members: tuple[str, ...],
                        endpoints: tuple[str, ...]) -> tuple[dict[str, str], dict[str, str]]:
    """(router settings, local session settings) of a team robot with the team credentials in
    ``path`` (:mod:`dslam.comm.team_auth`; none without a file). Every endpoint must then be
    ``tls/``, the credentials this robot's, their team this ``--team``."""
    tls_endpoints = [endpoint for endpoint in endpoints if endpoint.startswith("tls/")]
    if path is None:
        if tls_endpoints:
            raise ValueError(f"{tls_endpoints[0]}: a tls/ endpoint in a team needs --credentials (made by "
                             "'dslam credentials --team')")
        return {}, {}
    from dslam.comm.team_auth import load_team_credentials, team_client_settings, team_router_settings

    credentials = load_team_credentials(path)
    if credentials.user != robot:
        raise ValueError(f"--credentials {path}: they are {credentials.user!r}'s, but --robot is {robot!r}")
    if set(credentials.team) != set(members):
        raise ValueError(f"--credentials {path}: made for the team {list(credentials.team)}, not --team {list(members)}")
    plain = [endpoint for endpoint in endpoints if not endpoint.startswith("tls/")]
    if plain:
        raise ValueError(f"--credentials in a team: {plain[0]} is not tls/HOST:PORT (mutual TLS is the robots' "
                         "login; a plain link would carry no identity)")
    return team_router_settings(credentials), team_client_settings(credentials)


def _print_agent(summary: dict) -> int:
    figures = summary["pipeline"]
    print(json.dumps({"robot": summary["robot"], "frames": summary["frames"], "released": summary["released"],
                      "N": figures["N"], "late_frames": figures["late_frames"], "images_served": summary["images_served"],
                      "anchored": summary["anchored"]}))
    return 0 if summary["released"] else 1
