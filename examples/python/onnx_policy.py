#!/usr/bin/env python3
"""A dialnav policy on a robot from its ONNX export alone (no dialnav binary).

`learner export --checkpoint DIR --out policy.onnx` writes the model and
policy.json, its sidecar. `OnnxPolicy` below is everything the robot side
does with them: it keeps the dialog state tracker, encodes the input as the
sidecar lists it, carries the LSTM's h and c from turn to turn, zeroes them
at each episode's start, and for DP+P carries out a decision with the
planner the sidecar describes. Needs numpy and onnxruntime.

    python3 onnx_policy.py --model policy.onnx [--house NAME] [--ask]
        plays one conversation in the terminal and prints each turn's act
        (every move arrives, the user stays with the robot; --ask reads the
        user's answer each turn: yes, no or empty)
    python3 onnx_policy.py --model policy.onnx --serve 127.0.0.1:0
        serves it as dialnav.v1.Policy (stubs: examples/python/generate),
        so that `learner eval --policy-server` can score it
"""

import argparse
import json
import os
import sys

import numpy as np
import onnxruntime as ort


class OnnxPolicy:
    """One conversation at a time with an exported policy."""

    def __init__(self, model_path, threads=1):
        with open(model_path[: -len(".onnx")] + ".json") as f:
            self.side = json.load(f)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(model_path, options, providers=["CPUExecutionProvider"])
        self.rooms = self.side["domain"]["rooms"]
        self.entity_room = [e["room"] for e in self.side["domain"]["entities"]]
        self.max_steps = self.side["max_steps"]
        # Where each feature sits in the input.
        self.at = {}
        for i in self.side["input"]:
            key = (i["feature"], i.get("room"), i.get("entity"), i.get("state"), i.get("action"))
            self.at[key] = i["index"]
        actions = self.side["actions"]
        self.action = {(a["intent"], a.get("room"), a.get("entity")): a["index"] for a in actions}
        self.reset()

    def reset(self):
        """A new episode: zero state, every entity unknown, turn 0."""
        hidden = self.side["hidden"]
        self.h = np.zeros((1, hidden), np.float32)
        self.c = np.zeros((1, hidden), np.float32)
        self.tracker = ["unknown"] * len(self.entity_room)
        self.previous, self.turn, self.plan = None, 0, None

    def act(self, robot_room, user_present, feedback):
        """This turn's environment action index, from what the robot
        perceives: its room, whether the user is with it, and the user's
        answer to the previous action ("none", "positive", "negative")."""
        prev = self.side["actions"][self.previous] if self.previous is not None else None
        if prev is not None and prev["intent"] == "inform":
            e = prev["entity"]
            if feedback != "none":
                self.tracker[e] = feedback
            elif self.tracker[e] == "unknown":
                self.tracker[e] = "informed"
        if self.plan is None:
            index = self._decide(robot_room, user_present, feedback)
            target = self.side["actions"][self.side["outputs"][index]["action"]]
            # A DP+P decision: the planner first (ENV_SPEC §7), then the act.
            dpp_inform = self.side["method"] == "dp-p" and target["intent"] == "inform"
            self.plan = {"target": target["index"], "guided": False, "gotos": 0,
                         "room": self.entity_room[target["entity"]] if dpp_inform else None}
        action = self._next_of_plan(robot_room)
        self.previous, self.turn = action, self.turn + 1
        return action

    def _decide(self, robot_room, user_present, feedback):
        x = np.zeros((1, self.side["input_dim"]), np.float32)
        x[0, self.at[("robot_room", robot_room, None, None, None)]] = 1
        if ("user_present", None, None, None, None) in self.at and user_present:
            x[0, self.at[("user_present", None, None, None, None)]] = 1
            x[0, self.at[("user_room", robot_room, None, None, None)]] = 1
        for e, state in enumerate(self.tracker):
            x[0, self.at[("tracker", None, e, state, None)]] = 1
        x[0, self.at[("feedback", None, None, feedback, None)]] = 1
        if self.previous is not None:
            x[0, self.at[("previous_action", None, None, None, self.previous)]] = 1
        x[0, self.at[("time", None, None, None, None)]] = np.float32(self.turn) / np.float32(self.max_steps)
        self.last_input = x[0]
        logits, self.h, self.c = self.session.run(None, {"obs": x, "h": self.h, "c": self.c})
        return int(np.argmax(logits[0]))

    def _next_of_plan(self, robot_room):
        p, room = self.plan, self.plan["room"]
        if room is not None and room != robot_room and p["gotos"] < 2 * len(self.rooms) + 2:
            if not p["guided"]:
                p["guided"] = True
                return self.action[("guidance", room, None)]
            p["gotos"] += 1
            return self.action[("goto", room, None)]
        self.plan = None
        return p["target"]

    def over(self, action):
        """Whether the episode ends after this action."""
        return self.side["actions"][action]["intent"] == "report" or self.turn >= self.max_steps

    def act_text(self, action, house):
        """The act in the paper's format, an inform with the house's value."""
        a = self.side["actions"][action]
        houses = {h["name"]: h["values"] for h in self.side["domain"]["houses"]}
        value = houses[house][a["entity"]] if "entity" in a else None
        return a["act"].replace("{value}", value or "none")


def play(policy, house, ask):
    """One conversation in the terminal: the user stays with the robot, every
    move arrives (the robot is where its last goto went)."""
    room, feedback = policy.side["domain"]["entrance"], "none"
    policy.reset()
    while True:
        action = policy.act(room, True, feedback)
        a = policy.side["actions"][action]
        over = policy.over(action)
        print(json.dumps({"turn": policy.turn - 1, "action_index": action,
                          "dialog_act": policy.act_text(action, house), "session_over": over}))
        if over:
            return
        if a["intent"] == "goto":
            room = a["room"]
        answer = input("user (yes/no/empty)> ").strip() if ask else ""
        feedback = {"yes": "positive", "no": "negative"}.get(answer, "none")


def serve(model, address):
    """dialnav.v1.Policy over gRPC, arg-max, one OnnxPolicy per session."""
    from concurrent import futures
    import itertools
    import grpc
    sys.path.insert(0, os.environ.get("DIALNAV_POLICY_STUBS")
                    or os.path.join(os.path.dirname(os.path.abspath(__file__)), "generated"))
    from dialnav.v1 import policy_pb2 as pb, policy_pb2_grpc as rpc

    feedback = {pb.FEEDBACK_NONE: "none", pb.FEEDBACK_POSITIVE: "positive", pb.FEEDBACK_NEGATIVE: "negative"}
    side = OnnxPolicy(model).side
    sessions, ids = {}, itertools.count()

    class Policy(rpc.PolicyServicer):
        def Describe(self, request, context):
            d = side["domain"]
            return pb.PolicyInfo(method=side["method"], houses=[h["name"] for h in d["houses"]],
                                 rooms=d["rooms"], entrance=d["entrance"],
                                 max_steps=side["max_steps"], num_actions=len(side["actions"]))

        def OpenSession(self, request, context):
            sid = str(next(ids))
            sessions[sid] = (OnnxPolicy(model), request.house)
            return pb.OpenSessionReply(session_id=sid, ttl_seconds=0)

        def Act(self, request, context):
            policy, house = sessions[request.session_id]
            p = request.perception
            action = policy.act(p.robot_room, p.user_present, feedback[p.feedback])
            a = side["actions"][action]
            return pb.ActReply(action_index=action, dialog_act=policy.act_text(action, house),
                               intent=a["intent"], room=a.get("room", ""), slot=a.get("slot", ""),
                               turn=policy.turn - 1, session_over=policy.over(action))

        def CloseSession(self, request, context):
            sessions.pop(request.session_id, None)
            return pb.CloseSessionReply()

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=1))
    rpc.add_PolicyServicer_to_server(Policy(), server)
    port = server.add_insecure_port(address)
    server.start()
    print(f"listening on {address.rsplit(':', 1)[0]}:{port}", flush=True)
    server.wait_for_termination()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="the .onnx file (its .json beside it)")
    ap.add_argument("--house", help="the house the robot shows (default: the domain's first)")
    ap.add_argument("--ask", action="store_true", help="read the user's answer each turn from stdin")
    ap.add_argument("--serve", metavar="HOST:PORT", help="serve dialnav.v1.Policy instead of playing")
    args = ap.parse_args()
    if args.serve:
        serve(args.model, args.serve)
    else:
        policy = OnnxPolicy(args.model)
        play(policy, args.house or policy.side["domain"]["houses"][0]["name"], args.ask)


if __name__ == "__main__":
    main()
