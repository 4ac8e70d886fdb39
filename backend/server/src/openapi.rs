//! The OpenAPI 3.0 document of `/api/v1`, served at `/api/v1/openapi.json`.
//!
//! Operations are listed once in [`OPERATIONS`]; their request and response schemas come from the
//! wire types themselves (`schemars`), so the document cannot describe fields the server does not
//! send. A test asks the router for every listed operation and fails if one is missing.

use mnav_protocol::api::*;
use schemars::generate::SchemaSettings;
use schemars::{JsonSchema, SchemaGenerator};
use serde_json::{Map, Value, json};

/// What an operation takes or gives.
#[derive(Debug, Clone, Copy)]
pub enum Body {
    None,
    Json(fn(&mut SchemaGenerator) -> Value),
    JsonList(fn(&mut SchemaGenerator) -> Value),
    Png,
}

fn schema<T: JsonSchema>(generator: &mut SchemaGenerator) -> Value {
    generator.subschema_for::<T>().to_value()
}

/// One documented operation.
#[derive(Debug, Clone, Copy)]
pub struct Operation {
    pub method: &'static str,
    pub path: &'static str,
    pub summary: &'static str,
    pub request: Body,
    pub response: Body,
    /// The success status.
    pub status: u16,
    /// Needs the token (when the server has one) and the control lease.
    pub control: bool,
}

const fn op(
    method: &'static str,
    path: &'static str,
    summary: &'static str,
    request: Body,
    response: Body,
    status: u16,
    control: bool,
) -> Operation {
    Operation {
        method,
        path,
        summary,
        request,
        response,
        status,
        control,
    }
}

use Body::{Json as J, JsonList as L, None as N, Png};

/// Every operation of `/api/v1` (paths relative to it).
pub const OPERATIONS: &[Operation] = &[
    op(
        "get",
        "/health",
        "Server health",
        N,
        J(schema::<Health>),
        200,
        false,
    ),
    op("get", "/openapi.json", "This document", N, N, 200, false),
    op(
        "get",
        "/robots",
        "Robots this server drives",
        N,
        L(schema::<RobotInfo>),
        200,
        false,
    ),
    op(
        "get",
        "/robots/{robot}",
        "One robot",
        N,
        J(schema::<RobotInfo>),
        200,
        false,
    ),
    op(
        "get",
        "/control",
        "Who moves the robot",
        N,
        J(schema::<ControlStatus>),
        200,
        false,
    ),
    op(
        "post",
        "/control/lease",
        "Take the control lease (if free)",
        N,
        J(schema::<ControlStatus>),
        200,
        true,
    ),
    op(
        "delete",
        "/control/lease",
        "Give the control lease up",
        N,
        J(schema::<ControlStatus>),
        200,
        true,
    ),
    op(
        "post",
        "/teleop",
        "Drive: repeat at 10-20 Hz; the watchdog stops the robot 250 ms after the last",
        J(schema::<Velocity>),
        J(schema::<ControlStatus>),
        200,
        true,
    ),
    op(
        "post",
        "/estop",
        "Engage (anyone) or release (lease holder) the emergency stop",
        J(schema::<EstopRequest>),
        J(schema::<ControlStatus>),
        200,
        true,
    ),
    op(
        "get",
        "/recordings",
        "Teach recordings",
        N,
        L(schema::<Recording>),
        200,
        false,
    ),
    op(
        "post",
        "/recordings",
        "Start recording a teach route",
        J(schema::<StartRecording>),
        J(schema::<Recording>),
        201,
        true,
    ),
    op(
        "get",
        "/recordings/{id}",
        "One recording",
        N,
        J(schema::<Recording>),
        200,
        false,
    ),
    op(
        "delete",
        "/recordings/{id}",
        "Delete a recording (maps keep their copies)",
        N,
        N,
        204,
        true,
    ),
    op(
        "post",
        "/recordings/{id}/stop",
        "Stop the running recording",
        N,
        J(schema::<Recording>),
        200,
        true,
    ),
    op(
        "get",
        "/recordings/{id}/frames",
        "A recording's stored frames",
        N,
        L(schema::<RecordedFrame>),
        200,
        false,
    ),
    op(
        "get",
        "/recordings/{id}/frames/{index}/image",
        "A recorded frame (PNG)",
        N,
        Png,
        200,
        false,
    ),
    op("get", "/maps", "Built maps", N, L(schema::<MapInfo>), 200, false),
    op(
        "post",
        "/maps",
        "Build a map from a recording (a background job)",
        J(schema::<BuildMapRequest>),
        J(schema::<Job>),
        202,
        true,
    ),
    op(
        "get",
        "/maps/{id}",
        "One map",
        N,
        J(schema::<MapInfo>),
        200,
        false,
    ),
    op(
        "delete",
        "/maps/{id}",
        "Delete a map and its goals",
        N,
        N,
        204,
        true,
    ),
    op(
        "get",
        "/maps/{id}/frames/{index}/image",
        "A map frame (PNG)",
        N,
        Png,
        200,
        false,
    ),
    op(
        "get",
        "/maps/{id}/goals",
        "A map's goals",
        N,
        L(schema::<GoalInfo>),
        200,
        false,
    ),
    op(
        "post",
        "/maps/{id}/goals",
        "Set a goal by clicking a pixel of a map frame",
        J(schema::<GoalRequest>),
        J(schema::<GoalInfo>),
        201,
        true,
    ),
    op(
        "get",
        "/goals/{id}",
        "One goal",
        N,
        J(schema::<GoalInfo>),
        200,
        false,
    ),
    op("delete", "/goals/{id}", "Delete a goal", N, N, 204, true),
    op(
        "get",
        "/goals/{id}/mask",
        "A goal's region (PNG mask)",
        N,
        Png,
        200,
        false,
    ),
    op("get", "/jobs", "Background jobs", N, L(schema::<Job>), 200, false),
    op("get", "/jobs/{id}", "One job", N, J(schema::<Job>), 200, false),
    op(
        "post",
        "/jobs/{id}/cancel",
        "Cancel a running job",
        N,
        J(schema::<Job>),
        202,
        true,
    ),
    op(
        "get",
        "/navigation",
        "The navigation loop",
        N,
        J(schema::<NavigationStatus>),
        200,
        false,
    ),
    op(
        "get",
        "/navigation/history",
        "Cost to go of the current (or last) run over the last minute",
        N,
        L(schema::<CostSample>),
        200,
        false,
    ),
    op(
        "post",
        "/navigation/start",
        "Navigate to a goal",
        J(schema::<StartNavigation>),
        J(schema::<NavigationStatus>),
        200,
        true,
    ),
    op(
        "post",
        "/navigation/pause",
        "Pause navigation (the robot stops)",
        N,
        J(schema::<NavigationStatus>),
        200,
        true,
    ),
    op(
        "post",
        "/navigation/resume",
        "Resume navigation",
        N,
        J(schema::<NavigationStatus>),
        200,
        true,
    ),
    op(
        "post",
        "/navigation/stop",
        "Stop navigation",
        N,
        J(schema::<NavigationStatus>),
        200,
        true,
    ),
    op(
        "get",
        "/settings",
        "Settings",
        N,
        J(schema::<Settings>),
        200,
        false,
    ),
    op(
        "put",
        "/settings",
        "Change settings (any subset of fields)",
        J(schema::<SettingsPatch>),
        J(schema::<Settings>),
        200,
        true,
    ),
    op(
        "get",
        "/sim",
        "The simulated robot's ground truth",
        N,
        J(schema::<SimPose>),
        200,
        false,
    ),
    op(
        "get",
        "/sim/floorplan",
        "How the floor-plan image maps to the floor",
        N,
        J(schema::<FloorPlanInfo>),
        200,
        false,
    ),
    op(
        "get",
        "/sim/floorplan.png",
        "The simulated scene's floor plan (PNG)",
        N,
        Png,
        200,
        false,
    ),
    op(
        "post",
        "/sim/reset",
        "Put the simulated robot somewhere (default: its start)",
        J(schema::<SimReset>),
        J(schema::<ControlStatus>),
        200,
        true,
    ),
    op(
        "get",
        "/meshcat",
        "WebSocket: the 3D view in meshcat's protocol (msgpack commands); ?map=ID",
        N,
        N,
        101,
        false,
    ),
    op(
        "get",
        "/ws",
        "WebSocket: ServerMessage out (JSON text; binary images), ClientMessage in; ?name=OPERATOR (&token= off loopback)",
        N,
        N,
        101,
        false,
    ),
];

fn content(generator: &mut SchemaGenerator, body: Body) -> Option<Value> {
    match body {
        Body::None => None,
        Body::Json(f) => Some(json!({ "application/json": { "schema": f(generator) } })),
        Body::JsonList(f) => {
            Some(json!({ "application/json": { "schema": { "type": "array", "items": f(generator) } } }))
        }
        Body::Png => Some(json!({ "image/png": { "schema": { "type": "string", "format": "binary" } } })),
    }
}

/// The document.
pub fn document() -> Value {
    let mut generator = SchemaSettings::openapi3().into_generator();
    let error = schema::<ApiErrorBody>(&mut generator);
    // The WebSocket's message types are documented as components too.
    schema::<ServerMessage>(&mut generator);
    schema::<ClientMessage>(&mut generator);
    let mut paths: Map<String, Value> = Map::new();
    for o in OPERATIONS {
        let mut operation = Map::new();
        operation.insert("summary".into(), o.summary.into());
        let params: Vec<Value> = o
            .path
            .split('/')
            .filter_map(|seg| seg.strip_prefix('{').and_then(|s| s.strip_suffix('}')))
            .map(|name| {
                let ty = if name == "id" && o.path.starts_with("/robots") {
                    "string"
                } else {
                    "integer"
                };
                json!({ "name": name, "in": "path", "required": true, "schema": { "type": ty } })
            })
            .collect();
        if !params.is_empty() {
            operation.insert("parameters".into(), Value::Array(params));
        }
        if let Some(c) = content(&mut generator, o.request) {
            operation.insert("requestBody".into(), json!({ "required": true, "content": c }));
        }
        let mut ok = json!({ "description": "success" });
        if let Some(c) = content(&mut generator, o.response) {
            ok["content"] = c;
        }
        let mut responses = Map::new();
        responses.insert(o.status.to_string(), ok);
        responses.insert(
            "4XX".into(),
            json!({ "description": "the request was refused (reason in the body)", "content": { "application/json": { "schema": error.clone() } } }),
        );
        operation.insert("responses".into(), Value::Object(responses));
        if o.control {
            operation.insert("security".into(), json!([{ "token": [] }]));
        }
        paths
            .entry(o.path.to_string())
            .or_insert_with(|| Value::Object(Map::new()))
            .as_object_mut()
            .map(|m| m.insert(o.method.to_string(), Value::Object(operation)));
    }
    let schemas = generator.take_definitions(true);
    json!({
        "openapi": "3.0.3",
        "info": {
            "title": "MASt3R-Nav",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "Visual navigation on a pixel-relative 3D map: robots, teach recordings, maps, goals, navigation.",
        },
        "servers": [{ "url": "/api/v1" }],
        "paths": paths,
        "components": {
            "schemas": schemas,
            "securitySchemes": { "token": { "type": "http", "scheme": "bearer" } },
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The frontend's TypeScript types are generated from this document (`npm run gen`), so the
    /// committed copy must be the current one.
    #[test]
    fn the_frontend_has_the_current_document() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../frontend/src/api/openapi.json");
        let text = serde_json::to_string_pretty(&document()).unwrap() + "\n";
        if std::env::var_os("MNAV_BLESS").is_some() {
            std::fs::write(&path, &text).unwrap();
            return;
        }
        let committed = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            committed == text,
            "{} is out of date: run `MNAV_BLESS=1 cargo test -p mnav-server openapi`, then `npm run build` in frontend/",
            path.display()
        );
    }
}
