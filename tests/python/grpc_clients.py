"""Python's grpcio clients against a running coordinator: server reflection
in v1alpha (grpcio-reflection's own client) and v1 (the same messages on the
v1 method, which is wire-identical), and the standard health service.

Usage: grpc_clients.py HOST:PORT [TOKEN_FILE]. Prints one JSON object:
what each client saw. The Rust test (tests/clients.rs) checks it.
"""

import json
import sys

import grpc
from google.protobuf import descriptor_pool
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

V1 = "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"


def main():
    addr = sys.argv[1]
    metadata = ()
    if len(sys.argv) > 2:
        token = open(sys.argv[2]).read().strip()
        metadata = (("authorization", f"Bearer {token}"),)
    channel = grpc.insecure_channel(addr)
    grpc.channel_ready_future(channel).result(timeout=30)
    listing = reflection_pb2.ServerReflectionRequest(list_services="")

    alpha = reflection_pb2_grpc.ServerReflectionStub(channel)
    (answer,) = alpha.ServerReflectionInfo(iter([listing]), metadata=metadata, timeout=30)
    alpha_services = sorted(s.name for s in answer.list_services_response.service)

    v1 = channel.stream_stream(
        V1,
        request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
        response_deserializer=reflection_pb2.ServerReflectionResponse.FromString,
    )
    (answer,) = v1(iter([listing]), metadata=metadata, timeout=30)
    v1_services = sorted(s.name for s in answer.list_services_response.service)

    # The descriptors themselves, through v1alpha: enough for a dynamic
    # client to call every method.
    pool = descriptor_pool.DescriptorPool(ProtoReflectionDescriptorDatabase(channel))
    coordinator = pool.FindServiceByName("mergesweep.v1.Coordinator")
    health_desc = pool.FindServiceByName("grpc.health.v1.Health")

    health = health_pb2_grpc.HealthStub(channel)
    serving = {
        name or "(server)": health_pb2.HealthCheckResponse.ServingStatus.Name(
            health.Check(health_pb2.HealthCheckRequest(service=name), timeout=30).status
        )
        for name in ("", "mergesweep.v1.Coordinator")
    }
    print(
        json.dumps(
            {
                "v1alpha_services": alpha_services,
                "v1_services": v1_services,
                "coordinator_methods": sorted(m.name for m in coordinator.methods),
                "health_methods": sorted(m.name for m in health_desc.methods),
                "health": serving,
            }
        )
    )


if __name__ == "__main__":
    main()
