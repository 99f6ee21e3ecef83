#!/usr/bin/env python3
"""A robot's side of dialnav's policy server (`learner serve-policy`).

Opens a session in a house, then each turn sends what the robot perceives
(its room, whether the user is with it, the user's answer to the robot's last
action) and prints the action the policy chose, until the policy reports or
the session reaches its last turn. A real robot fills the perception from its
localisation and speech understanding; this example assumes every move
arrives, the user stays with the robot and answers nothing, or reads each
turn's answer from stdin with --ask.

    examples/python/generate                      # the stubs, once
    python3 examples/python/policy_client.py --server 127.0.0.1:50052 \
        --house maple-01 [--token-file FILE] [--ask] [--turns N]

Each turn prints one JSON object: turn, action_index, dialog_act, intent,
room, slot, value, session_over.
"""

import argparse
import json
import os
import sys

sys.path.insert(
    0,
    os.environ.get("DIALNAV_POLICY_STUBS")
    or os.path.join(os.path.dirname(os.path.abspath(__file__)), "generated"),
)

import grpc  # noqa: E402
from dialnav.v1 import policy_pb2, policy_pb2_grpc  # noqa: E402

FEEDBACK = {
    "": policy_pb2.FEEDBACK_NONE,
    "yes": policy_pb2.FEEDBACK_POSITIVE,
    "no": policy_pb2.FEEDBACK_NEGATIVE,
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", default="127.0.0.1:50052", help="HOST:PORT of learner serve-policy")
    ap.add_argument("--house", help="the house the robot shows (default: the policy's first)")
    ap.add_argument("--token-file", help="the bearer token the server asks for")
    ap.add_argument("--turns", type=int, default=0, help="stop after N turns (0: until the session is over)")
    ap.add_argument("--ask", action="store_true", help="read the user's answer each turn from stdin: yes, no or empty")
    args = ap.parse_args()

    metadata = []
    if args.token_file:
        with open(args.token_file) as f:
            metadata.append(("authorization", "Bearer " + f.read().strip()))

    with grpc.insecure_channel(args.server) as channel:
        policy = policy_pb2_grpc.PolicyStub(channel)
        info = policy.Describe(policy_pb2.DescribeRequest(), metadata=metadata)
        house = args.house or info.houses[0]
        session = policy.OpenSession(policy_pb2.OpenSessionRequest(house=house), metadata=metadata)
        room, feedback, turn = info.entrance, policy_pb2.FEEDBACK_NONE, 0
        try:
            while True:
                perception = policy_pb2.Perception(robot_room=room, user_present=True, feedback=feedback)
                reply = policy.Act(
                    policy_pb2.ActRequest(session_id=session.session_id, perception=perception),
                    metadata=metadata,
                )
                print(json.dumps({
                    "turn": reply.turn,
                    "action_index": reply.action_index,
                    "dialog_act": reply.dialog_act,
                    "intent": reply.intent,
                    "room": reply.room,
                    "slot": reply.slot,
                    "value": reply.value,
                    "session_over": reply.session_over,
                }), flush=True)
                turn += 1
                if reply.session_over or (args.turns and turn >= args.turns):
                    break
                # Carry the action out. A goto moves one hop toward its room
                # and a guidance walks there with the user; knowing no map,
                # this example assumes the robot arrives (a robot's
                # navigation stack would report the room it is in).
                if reply.intent in ("goto", "guidance"):
                    room = reply.room
                feedback = policy_pb2.FEEDBACK_NONE
                if args.ask and reply.intent == "inform":
                    answer = input(f"{reply.dialog_act} — the user says (yes/no/empty): ").strip().lower()
                    while answer not in FEEDBACK:
                        answer = input("yes, no, or empty for no answer: ").strip().lower()
                    feedback = FEEDBACK[answer]
        finally:
            policy.CloseSession(policy_pb2.CloseSessionRequest(session_id=session.session_id), metadata=metadata)


if __name__ == "__main__":
    try:
        main()
    except grpc.RpcError as e:
        print(f"policy_client: {e.code().name}: {e.details()}", file=sys.stderr)
        sys.exit(1)
