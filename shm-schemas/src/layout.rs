//! Machine-readable description of the wire protocol, for peers in other languages (the Python
//! client builds its ctypes mirror from it and checks it field by field).

use core::mem::{align_of, offset_of, size_of};

use iceoryx2::prelude::ZeroCopySend;
use serde_json::{json, Value};

use crate::client_to_service as c2s;
use crate::service_to_client as s2c;
use crate::{ports, RequestHeader, ResponseHeader, ViewDesc};

macro_rules! field {
    ($ty:ty, $name:ident, $elem:expr, $count:expr) => {
        json!({
            "name": stringify!($name),
            "offset": offset_of!($ty, $name),
            "type": $elem,
            "count": $count,
        })
    };
}

fn type_name<T: ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` is only marked unsafe because a wrong name breaks peers; reading the
    // name the derive generated is harmless.
    #[allow(unsafe_code)]
    unsafe {
        <T as ZeroCopySend>::type_name()
    }
}

fn view_desc() -> Value {
    json!({
        "type_name": type_name::<ViewDesc>(),
        "size": size_of::<ViewDesc>(),
        "align": align_of::<ViewDesc>(),
        "fields": [
            field!(ViewDesc, role, "u32", 1),
            field!(ViewDesc, width, "u32", 1),
            field!(ViewDesc, height, "u32", 1),
            field!(ViewDesc, image_offset, "u32", 1),
            field!(ViewDesc, seg_offset, "u32", 1),
            field!(ViewDesc, reserved, "u32", 1),
        ],
    })
}

fn request_header() -> Value {
    json!({
        "type_name": type_name::<RequestHeader>(),
        "size": size_of::<RequestHeader>(),
        "align": align_of::<RequestHeader>(),
        "fields": [
            field!(RequestHeader, protocol_version, "u32", 1),
            field!(RequestHeader, kind, "u32", 1),
            field!(RequestHeader, flags, "u32", 1),
            field!(RequestHeader, num_views, "u32", 1),
            field!(RequestHeader, session_id, "u64", 1),
            field!(RequestHeader, episode_id, "u64", 1),
            field!(RequestHeader, step_index, "u64", 1),
            field!(RequestHeader, listener_id, "u64", 2),
            field!(RequestHeader, seed, "u64", 1),
            field!(RequestHeader, proprio_offset, "u32", 1),
            field!(RequestHeader, proprio_len, "u32", 1),
            field!(RequestHeader, task_kind, "u32", 1),
            field!(RequestHeader, task_offset, "u32", 1),
            field!(RequestHeader, task_len, "u32", 1),
            field!(RequestHeader, override_chunk, "u32", 1),
            field!(RequestHeader, override_period, "u32", 1),
            field!(RequestHeader, override_decay, "f32", 1),
            field!(RequestHeader, views, type_name::<ViewDesc>(), crate::MAX_VIEWS),
            field!(RequestHeader, model, "u8", crate::MODEL_NAME_LEN),
        ],
    })
}

fn response_header() -> Value {
    json!({
        "type_name": type_name::<ResponseHeader>(),
        "size": size_of::<ResponseHeader>(),
        "align": align_of::<ResponseHeader>(),
        "fields": [
            field!(ResponseHeader, protocol_version, "u32", 1),
            field!(ResponseHeader, status, "u32", 1),
            field!(ResponseHeader, kind, "u32", 1),
            field!(ResponseHeader, flags, "u32", 1),
            field!(ResponseHeader, session_id, "u64", 1),
            field!(ResponseHeader, episode_id, "u64", 1),
            field!(ResponseHeader, step_index, "u64", 1),
            field!(ResponseHeader, action_dim, "u32", 1),
            field!(ResponseHeader, chunk_len, "u32", 1),
            field!(ResponseHeader, action_offset, "u32", 1),
            field!(ResponseHeader, chunk_offset, "u32", 1),
            field!(ResponseHeader, chunk_row, "u32", 1),
            field!(ResponseHeader, track_views, "u32", 1),
            field!(ResponseHeader, track_points, "u32", 1),
            field!(ResponseHeader, track_len, "u32", 1),
            field!(ResponseHeader, tracks_offset, "u32", 1),
            field!(ResponseHeader, query_points_offset, "u32", 1),
            field!(ResponseHeader, period, "u32", 1),
            field!(ResponseHeader, message_len, "u32", 1),
            field!(ResponseHeader, timings_us, "u32", crate::NUM_STAGES),
            field!(ResponseHeader, message, "u8", crate::MESSAGE_LEN),
        ],
    })
}

/// The layout description as a JSON value.
pub fn layout_value() -> Value {
    json!({
        "format": "samtm-shm-layout",
        "protocol_version": crate::PROTOCOL_VERSION,
        "services": {
            "step": {"name": crate::names::step_service("{name}"), "pattern": "request_response",
                     "request_payload": "[u8]", "request_header": type_name::<RequestHeader>(),
                     "response_payload": "[u8]", "response_header": type_name::<ResponseHeader>(),
                     "max_clients": ports::MAX_CLIENTS, "max_servers": 2, "max_nodes": ports::MAX_NODES,
                     "max_active_requests_per_client": ports::MAX_ACTIVE_REQUESTS_PER_CLIENT,
                     "max_loaned_requests": 1, "max_response_buffer_size": 2,
                     "max_borrowed_responses_per_pending_response": 1},
            "request_ready": {"name": crate::names::request_ready_event("{name}"), "pattern": "event",
                              "event_id": ports::REQUEST_READY_EVENT},
            "response_ready": {"name": crate::names::response_ready_event("{name}"), "pattern": "event",
                               "event_id": ports::RESPONSE_READY_EVENT},
            "event_settings": {"max_nodes": ports::MAX_NODES, "max_listeners": ports::MAX_CLIENTS + 4,
                               "max_notifiers": ports::MAX_CLIENTS + 4, "event_id_max_value": 8},
            "default_name": crate::names::DEFAULT_NAME,
            "service_node_name": crate::names::service_node("{name}"),
        },
        "domain": {"env": crate::domain::DOMAIN_ENV, "default": crate::domain::DEFAULT_DOMAIN,
                   "iceoryx2_global_prefix": crate::domain::prefix("{domain}")},
        "limits": {
            "max_views": crate::MAX_VIEWS, "max_width": crate::MAX_WIDTH, "max_height": crate::MAX_HEIGHT,
            "max_proprio": crate::MAX_PROPRIO, "max_task_bytes": crate::MAX_TASK_BYTES,
            "max_request_bytes": crate::MAX_REQUEST_BYTES, "max_action_dim": crate::MAX_ACTION_DIM,
            "max_chunk": crate::MAX_CHUNK, "max_track_points": crate::MAX_TRACK_POINTS,
            "max_track_len": crate::MAX_TRACK_LEN, "max_response_bytes": crate::MAX_RESPONSE_BYTES,
            "message_len": crate::MESSAGE_LEN, "model_name_len": crate::MODEL_NAME_LEN, "num_stages": crate::NUM_STAGES, "num_metrics": crate::NUM_METRICS,
        },
        "types": {
            "ViewDesc": view_desc(),
            "RequestHeader": request_header(),
            "ResponseHeader": response_header(),
        },
        "enums": {
            "RequestKind": {"Step": 1, "Health": 2, "EndSession": 3},
            "ViewRole": {"External": 0, "Wrist": 1},
            "Status": {"Ok": 0, "VersionMismatch": 1, "InvalidInput": 2, "UnknownSession": 3,
                       "MasksRequired": 4, "Rejected": 5, "Internal": 6, "OutOfOrder": 7,
                       "StepRunning": 8},
            "Stage": {"Validate": 0, "Session": 1, "BatchWait": 2, "Preprocess": 3, "Planner": 4,
                      "Policy": 5, "Ensemble": 6, "Total": 7},
            "Metric": {"Requests": 0, "Errors": 1, "OpenSessions": 2, "ModelRuns": 3, "ModelSteps": 4,
                       "P50Ns": 5, "P99Ns": 6, "P999Ns": 7, "MaxNs": 8, "SessionsReleasedDead": 9,
                       "SessionsReleasedIdle": 10, "UptimeMs": 11, "Replays": 12},
            "TaskKind": {"None": c2s::TASK_NONE, "Embedding": c2s::TASK_EMBEDDING, "Text": c2s::TASK_TEXT},
        },
        "flags": {
            "request": {"EPISODE_START": c2s::FLAG_EPISODE_START, "WANT_TRACKS": c2s::FLAG_WANT_TRACKS,
                        "NOTIFY": c2s::FLAG_NOTIFY, "OVERRIDE_DECAY": c2s::FLAG_OVERRIDE_DECAY},
            "response": {"MODEL_RAN": s2c::RESP_FLAG_MODEL_RAN, "HAS_TRACKS": s2c::RESP_FLAG_HAS_TRACKS,
                         "REPLAYED": s2c::RESP_FLAG_REPLAYED},
            "no_segmentation": c2s::NO_SEGMENTATION,
        },
        "request_slice": "per view: RGB8 image (width*height*3, row-major) then optional u8 class labels (width*height); then proprio f32 LE at a 4-byte aligned offset; then task bytes. All positions are the header's offsets.",
        "response_slice": "step: action (A f32 LE), chunk (k*A f32), tracks (views*points*track_len*2 f32), query points (views*points*2 f32) at the header's offsets; health: num_metrics u64 LE in Metric order.",
    })
}

/// The layout description, pretty-printed JSON.
pub fn layout_json() -> String {
    serde_json::to_string_pretty(&layout_value()).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_names_every_field_with_its_offset() {
        let v = layout_value();
        assert_eq!(v["protocol_version"], crate::PROTOCOL_VERSION);
        let req = &v["types"]["RequestHeader"];
        assert_eq!(req["type_name"], "samtm::RequestHeader");
        assert_eq!(req["size"], 224);
        let fields = req["fields"].as_array().unwrap();
        let last = fields.last().unwrap();
        assert_eq!(last["name"], "model");
        assert_eq!(last["offset"], 192);
        // Fields are in offset order and do not overlap.
        let sizes = |t: &str| match t {
            "u8" => 1,
            "u32" | "f32" => 4,
            "u64" => 8,
            _ => 24,
        };
        let mut end = 0;
        for f in fields {
            let off = f["offset"].as_u64().unwrap();
            assert!(off >= end, "{f}");
            end = off + sizes(f["type"].as_str().unwrap()) * f["count"].as_u64().unwrap();
        }
        assert_eq!(end, 224);
        assert_eq!(v["types"]["ResponseHeader"]["size"], 240);
        assert_eq!(v["services"]["step"]["name"], "samtm/{name}/step");
    }
}
