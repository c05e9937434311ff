# An L7 proxy in front of neuropilot replicas, with session affinity on the x-session-id header
# the clients send with every call of a session (its creation included). Clients connect to the
# proxy's one address; the proxy hashes each call's x-session-id onto the ring of ready replicas
# (resolved from the headless Service's DNS name), so every call of a session reaches the replica
# that created it. A replica whose health says NOT_SERVING (it drains) leaves the ring; a
# session's next creation then lands on another one. See docs/deploy.md.
static_resources:
  listeners:
    - name: neuropilot
      address:
        socket_address: { address: 0.0.0.0, port_value: 50051 }
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: neuropilot
                codec_type: HTTP2
                # control streams last as long as a drive: no idle or request timeout on them
                stream_idle_timeout: 0s
                request_timeout: 0s
                route_config:
                  virtual_hosts:
                    - name: neuropilot
                      domains: ["*"]
                      routes:
                        - match: { prefix: "/" }
                          route:
                            cluster: neuropilot
                            timeout: 0s
                            hash_policy:
                              - header: { header_name: x-session-id }
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
  clusters:
    - name: neuropilot
      type: STRICT_DNS
      dns_lookup_family: V4_ONLY
      lb_policy: RING_HASH
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config:
            http2_protocol_options: {}
      load_assignment:
        cluster_name: neuropilot
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address: { address: neuropilot.default.svc.cluster.local, port_value: 50051 }
      health_checks:
        - timeout: 1s
          interval: 2s
          unhealthy_threshold: 1
          healthy_threshold: 1
          grpc_health_check: { service_name: neuropilot.v1.Controller }
