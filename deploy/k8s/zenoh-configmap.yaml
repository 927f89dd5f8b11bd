# The Zenoh configs of the secure profile, exactly what deploy/pki.py writes into each identity folder as
# zenoh.json5 (tests/test_deploy_files.py keeps them equal). The file names in them are relative to the
# json5's own folder, so each pod puts this file beside its ca.pem, cert.pem and key.pem.
apiVersion: v1
kind: ConfigMap
metadata:
  name: usfnav-zenoh
  namespace: usfnav
  labels:
    app.kubernetes.io/name: usfnav
data:
  learner.json5: |
    {
      "transport": {
        "shared_memory": {
          "enabled": false
        },
        "link": {
          "tx": {
            "lease": 20000,
            "keep_alive": 4,
            "queue": {
              "congestion_control": {
                "drop": {
                  "max_wait_before_drop_fragments": 1000000
                },
                "block": {
                  "wait_before_close": 20000000
                }
              }
            }
          },
          "rx": {
            "max_message_size": 268435456
          },
          "protocols": [
            "tls"
          ],
          "tls": {
            "root_ca_certificate": "ca.pem",
            "listen_certificate": "cert.pem",
            "listen_private_key": "key.pem",
            "enable_mtls": true
          }
        }
      },
      "access_control": {
        "enabled": true,
        "default_permission": "deny",
        "rules": [
          {
            "id": "actor-updates-in",
            "permission": "allow",
            "flows": [
              "ingress"
            ],
            "messages": [
              "put"
            ],
            "key_exprs": [
              "usfnav/*/gradients/*",
              "usfnav/*/rollouts/*",
              "usfnav/*/stats/*"
            ]
          },
          {
            "id": "actor-queries-in",
            "permission": "allow",
            "flows": [
              "ingress"
            ],
            "messages": [
              "query"
            ],
            "key_exprs": [
              "usfnav/*/learner/hello",
              "usfnav/*/learner/weights",
              "usfnav/*/learner/status"
            ]
          },
          {
            "id": "learner-replies-out",
            "permission": "allow",
            "flows": [
              "egress"
            ],
            "messages": [
              "reply"
            ],
            "key_exprs": [
              "usfnav/*/learner/hello",
              "usfnav/*/learner/weights",
              "usfnav/*/learner/status"
            ]
          },
          {
            "id": "actor-subscribes-in",
            "permission": "allow",
            "flows": [
              "ingress"
            ],
            "messages": [
              "declare_subscriber"
            ],
            "key_exprs": [
              "usfnav/*/weights",
              "usfnav/*/control"
            ]
          },
          {
            "id": "learner-broadcasts-out",
            "permission": "allow",
            "flows": [
              "egress"
            ],
            "messages": [
              "put"
            ],
            "key_exprs": [
              "usfnav/*/weights",
              "usfnav/*/control"
            ]
          },
          {
            "id": "actor-token-in",
            "permission": "allow",
            "flows": [
              "ingress"
            ],
            "messages": [
              "liveliness_token"
            ],
            "key_exprs": [
              "usfnav/*/alive/actors/*"
            ]
          },
          {
            "id": "actor-finds-learner-in",
            "permission": "allow",
            "flows": [
              "ingress"
            ],
            "messages": [
              "liveliness_query"
            ],
            "key_exprs": [
              "usfnav/*/alive/learner"
            ]
          },
          {
            "id": "actor-watches-learner-in",
            "permission": "allow",
            "flows": [
              "ingress"
            ],
            "messages": [
              "declare_liveliness_subscriber"
            ],
            "key_exprs": [
              "usfnav/*/alive/learner"
            ]
          },
          {
            "id": "learner-token-out",
            "permission": "allow",
            "flows": [
              "egress"
            ],
            "messages": [
              "liveliness_token"
            ],
            "key_exprs": [
              "usfnav/*/alive/learner"
            ]
          },
          {
            "id": "learner-subscribers-out",
            "permission": "allow",
            "flows": [
              "egress"
            ],
            "messages": [
              "declare_subscriber"
            ],
            "key_exprs": [
              "usfnav/*/gradients/*",
              "usfnav/*/rollouts/*",
              "usfnav/*/stats/*"
            ]
          },
          {
            "id": "learner-queryables-out",
            "permission": "allow",
            "flows": [
              "egress"
            ],
            "messages": [
              "declare_queryable"
            ],
            "key_exprs": [
              "usfnav/*/learner/hello",
              "usfnav/*/learner/weights",
              "usfnav/*/learner/status"
            ]
          }
        ],
        "subjects": [
          {
            "id": "ca-signed",
            "link_protocols": [
              "tls"
            ]
          }
        ],
        "policies": [
          {
            "id": "actors",
            "rules": [
              "actor-updates-in",
              "actor-queries-in",
              "learner-replies-out",
              "actor-subscribes-in",
              "learner-broadcasts-out",
              "actor-token-in",
              "actor-finds-learner-in",
              "actor-watches-learner-in",
              "learner-token-out",
              "learner-subscribers-out",
              "learner-queryables-out"
            ],
            "subjects": [
              "ca-signed"
            ]
          }
        ]
      }
    }
  relay.json5: |
    {
      "transport": {
        "shared_memory": {
          "enabled": false
        },
        "link": {
          "tx": {
            "lease": 20000,
            "keep_alive": 4,
            "queue": {
              "congestion_control": {
                "drop": {
                  "max_wait_before_drop_fragments": 1000000
                },
                "block": {
                  "wait_before_close": 20000000
                }
              }
            }
          },
          "rx": {
            "max_message_size": 268435456
          },
          "protocols": [
            "tls"
          ],
          "tls": {
            "root_ca_certificate": "ca.pem",
            "listen_certificate": "cert.pem",
            "listen_private_key": "key.pem",
            "connect_certificate": "cert.pem",
            "connect_private_key": "key.pem",
            "enable_mtls": true
          }
        }
      },
      "access_control": {
        "enabled": true,
        "default_permission": "deny",
        "rules": [
          {
            "id": "actor-updates-in",
            "permission": "allow",
            "flows": [
              "ingress"
            ],
            "messages": [
              "put"
            ],
            "key_exprs": [
              "usfnav/*/gradients/*",
              "usfnav/*/rollouts/*",
              "usfnav/*/stats/*"
            ]
          },
          {
            "id": "actor-queries-in",
            "permission": "allow",
            "flows": [
              "ingress"
            ],
            "messages": [
              "query"
            ],
            "key_exprs": [
              "usfnav/*/learner/hello",
              "usfnav/*/learner/weights",
              "usfnav/*/learner/status"
            ]
          },
          {
            "id": "learner-replies-out",
            "permission": "allow",
            "flows": [
              "egress"
            ],
            "messages": [
              "reply"
            ],
            "key_exprs": [
              "usfnav/*/learner/hello",
              "usfnav/*/learner/weights",
              "usfnav/*/learner/status"
            ]
          },
          {
            "id": "actor-subscribes-in",
            "permission": "allow",
            "flows": [
              "ingress"
            ],
            "messages": [
              "declare_subscriber"
            ],
            "key_exprs": [
              "usfnav/*/weights",
              "usfnav/*/control"
            ]
          },
          {
            "id": "learner-broadcasts-out",
            "permission": "allow",
            "flows": [
              "egress"
            ],
            "messages": [
              "put"
            ],
            "key_exprs": [
              "usfnav/*/weights",
              "usfnav/*/control"
            ]
          },
          {
            "id": "actor-token-in",
            "permission": "allow",
            "flows": [
              "ingress"
            ],
            "messages": [
              "liveliness_token"
            ],
            "key_exprs": [
              "usfnav/*/alive/actors/*"
            ]
          },
          {
            "id": "actor-finds-learner-in",
            "permission": "allow",
            "flows": [
              "ingress"
            ],
            "messages": [
              "liveliness_query"
            ],
            "key_exprs": [
              "usfnav/*/alive/learner"
            ]
          },
          {
            "id": "actor-watches-learner-in",
            "permission": "allow",
            "flows": [
              "ingress"
            ],
            "messages": [
              "declare_liveliness_subscriber"
            ],
            "key_exprs": [
              "usfnav/*/alive/learner"
            ]
          },
          {
            "id": "learner-token-out",
            "permission": "allow",
            "flows": [
              "egress"
            ],
            "messages": [
              "liveliness_token"
            ],
            "key_exprs": [
              "usfnav/*/alive/learner"
            ]
          },
          {
            "id": "learner-subscribers-out",
            "permission": "allow",
            "flows": [
              "egress"
            ],
            "messages": [
              "declare_subscriber"
            ],
            "key_exprs": [
              "usfnav/*/gradients/*",
              "usfnav/*/rollouts/*",
              "usfnav/*/stats/*"
            ]
          },
          {
            "id": "learner-queryables-out",
            "permission": "allow",
            "flows": [
              "egress"
            ],
            "messages": [
              "declare_queryable"
            ],
            "key_exprs": [
              "usfnav/*/learner/hello",
              "usfnav/*/learner/weights",
              "usfnav/*/learner/status"
            ]
          },
          {
            "id": "learner-all",
            "permission": "allow",
            "flows": [
              "ingress",
              "egress"
            ],
            "messages": [
              "put",
              "delete",
              "declare_subscriber",
              "query",
              "declare_queryable",
              "reply",
              "liveliness_token",
              "declare_liveliness_subscriber",
              "liveliness_query"
            ],
            "key_exprs": [
              "usfnav/**"
            ]
          }
        ],
        "subjects": [
          {
            "id": "ca-signed",
            "link_protocols": [
              "tls"
            ]
          },
          {
            "id": "learner",
            "cert_common_names": [
              "learner"
            ]
          }
        ],
        "policies": [
          {
            "id": "actors",
            "rules": [
              "actor-updates-in",
              "actor-queries-in",
              "learner-replies-out",
              "actor-subscribes-in",
              "learner-broadcasts-out",
              "actor-token-in",
              "actor-finds-learner-in",
              "actor-watches-learner-in",
              "learner-token-out",
              "learner-subscribers-out",
              "learner-queryables-out"
            ],
            "subjects": [
              "ca-signed"
            ]
          },
          {
            "id": "learner",
            "rules": [
              "learner-all"
            ],
            "subjects": [
              "learner"
            ]
          }
        ]
      }
    }
  actor.json5: |
    {
      "transport": {
        "shared_memory": {
          "enabled": false
        },
        "link": {
          "tx": {
            "lease": 20000,
            "keep_alive": 4,
            "queue": {
              "congestion_control": {
                "drop": {
                  "max_wait_before_drop_fragments": 1000000
                },
                "block": {
                  "wait_before_close": 20000000
                }
              }
            }
          },
          "rx": {
            "max_message_size": 268435456
          },
          "protocols": [
            "tls"
          ],
          "tls": {
            "root_ca_certificate": "ca.pem",
            "connect_certificate": "cert.pem",
            "connect_private_key": "key.pem",
            "enable_mtls": true
          }
        }
      }
    }
