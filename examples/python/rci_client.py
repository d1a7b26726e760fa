#!/usr/bin/env python3
"""A small grpcio client of the RCI coordinator.

Generates the Python stubs from proto/rci/v1 on first use (grpcio-tools), then either submits
a generate-and-label job and follows it, or labels trajectories of its own making.

    pip install -r examples/python/requirements.txt
    python examples/python/rci_client.py --addr 127.0.0.1:50051 submit --env reach --episodes 200
    python examples/python/rci_client.py --addr 127.0.0.1:50051 label
"""

import argparse
import os
import random
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def load_stubs():
    """The coordinator's stubs (compiled from proto/ at run time: rci_stubs.py)."""
    sys.path.insert(0, HERE)
    import rci_stubs

    return rci_stubs.load("coordinator_pb2", "coordinator_pb2_grpc", "trajectory_pb2")


def state_name(pb, job):
    return pb.JobState.Name(job.state).removeprefix("JOB_STATE_").lower()


def submit(args, pb, stub, tpb):
    req = pb.SubmitJobRequest(
        generate=tpb.GenerateSpec(env=args.env, episodes=args.episodes, seed=args.seed),
        cost_method=args.method,
    )
    job = stub.SubmitJob(req)
    print("submitted", job.job_id)
    for snap in stub.WatchJob(pb.GetJobRequest(job_id=job.job_id)):
        print(f"{state_name(pb, snap):9} stage={snap.stage:12} episodes={snap.episodes_done}/{snap.episodes}")
        last = snap
    if last.state != pb.JOB_STATE_SUCCEEDED:
        sys.exit(f"job ended {state_name(pb, last)}: {last.error}")
    print("dataset:", last.output_path)


def label(args, pb, stub, tpb):
    rng = random.Random(args.seed)
    obs_dim, act_dim = 4, 2

    def requests():
        yield pb.LabelRequest(header=pb.LabelHeader(obs_dim=obs_dim, act_dim=act_dim, cost_method=args.method, seed=args.seed))
        for _ in range(args.trajectories):
            n = rng.randint(5, 30)
            t = pb.UserTrajectory(
                observations=[rng.uniform(-1, 1) for _ in range(n * obs_dim)],
                actions=[rng.uniform(-1, 1) for _ in range(n * act_dim)],
                rewards=[rng.uniform(0, 1) for _ in range(n)],
            )
            if rng.random() < 0.5:
                t.first_unsafe = rng.randrange(n)
            yield pb.LabelRequest(trajectory=t)
        # Last: the end, with the count; without it the server treats the stream as cut
        # (a cancelled client) and labels nothing.
        yield pb.LabelRequest(end=pb.StreamEnd(messages=args.trajectories))

    rows = 0
    for resp in stub.LabelTrajectories(requests()):
        if resp.HasField("chunk"):
            rows += sum(resp.chunk.episode_lengths)
        else:
            s = resp.summary
            print(f"labeled {s.episodes} trajectories, {s.steps} steps ({rows} streamed back); dataset: {s.output_path}")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--addr", default="127.0.0.1:50051")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("submit")
    s.add_argument("--env", default="reach")
    s.add_argument("--episodes", type=int, default=200)
    s.add_argument("--method", default="uniform")
    s.add_argument("--seed", type=int, default=0)
    lb = sub.add_parser("label")
    lb.add_argument("--trajectories", type=int, default=20)
    lb.add_argument("--method", default="uniform")
    lb.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    import grpc

    pb, pb_grpc, tpb = load_stubs()
    with grpc.insecure_channel(args.addr) as channel:
        stub = pb_grpc.CoordinatorStub(channel)
        try:
            {"submit": submit, "label": label}[args.cmd](args, pb, stub, tpb)
        except grpc.RpcError as e:
            sys.exit(f"{e.code().name}: {e.details()}")


if __name__ == "__main__":
    main()
