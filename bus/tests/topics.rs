//! Typed topics on a session of their own (no network): what a receiver delivers, and that a
//! bad frame is counted and skipped rather than stopping it.

use std::time::{Duration, Instant};

use bus::topic::Next;
use bus::{Encoded, Qos, Queue, Session};
use proto::{Control, RunId, Status, Weights, keys};

fn status(updates: u64) -> Status {
    Status {
        updates,
        env_steps: 10 * updates,
        weights_version: updates + 1,
        actors: 2,
        lag_min: 0,
        lag_mean: 0.5,
        lag_max: 1,
        env_steps_per_s: 1.0,
        updates_per_s: 1.0,
        last_return: None,
        chunks_dropped: 0,
        decode_errors: 0,
        waiting_for_data: false,
    }
}

/// Wait (bounded) until `f` gives a value.
fn within<T>(mut f: impl FnMut() -> Option<T>) -> T {
    let start = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "nothing arrived in 10 s"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn a_frame_of_another_type_is_counted_and_skipped_and_the_next_one_delivered() {
    let s = Session::open_isolated().unwrap();
    let run = RunId::new("bus-test").unwrap();
    let mut rx = s
        .receiver::<Status>(keys::status(&run), Queue::Fifo(16))
        .unwrap();
    // A control message published on the status key: a well-formed frame of the wrong kind.
    let wrong = s
        .sender::<Control>(keys::status(&run), Qos::RELIABLE)
        .unwrap();
    let right = s
        .sender::<Status>(keys::status(&run), Qos::RELIABLE)
        .unwrap();
    std::thread::sleep(Duration::from_millis(100));
    wrong.put(&Control::Pause { learner: 0 }).unwrap();
    right.put(&status(3)).unwrap();
    let got = match rx.next_timeout(Duration::from_secs(10)) {
        Next::Msg(d) => d,
        Next::Timeout => panic!("the status did not arrive"),
        Next::Closed => panic!("the subscription closed"),
    };
    assert_eq!(got.msg, status(3));
    assert_eq!(got.key, keys::status(&run));
    assert_eq!(rx.decode_errors(), 1, "the control frame was counted");
    assert!(rx.try_next().is_none(), "nothing else queued");
    s.close();
}

#[test]
fn the_latest_weights_are_served_to_a_query_and_an_unset_server_answers_nothing() {
    let s = Session::open_isolated().unwrap();
    let run = RunId::new("bus-test").unwrap();
    let server = s
        .serve_latest::<Weights>(keys::weights_latest(&run))
        .unwrap();
    let none = s.fetch_latest::<Weights>(keys::weights_latest(&run), Duration::from_millis(300));
    assert!(none.is_none(), "nothing set yet");
    let w = Weights::new(5, 4, 40, vec![1, 2, 3]);
    server.set(&Encoded::new(&w).unwrap());
    let got =
        within(|| s.fetch_latest::<Weights>(keys::weights_latest(&run), Duration::from_secs(1)));
    assert_eq!(got, w);
    s.close();
}

#[test]
fn a_liveliness_query_lists_the_tokens_up_now() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let router = Session::open(&proto::bus::SessionSettings::learner(&ep)).unwrap();
    let run = RunId::new("bus-test").unwrap();
    let _learner = router
        .announce(keys::alive(&run, proto::Role::Learner, 9).unwrap())
        .unwrap();
    let client = Session::open(&proto::bus::SessionSettings::member(&ep)).unwrap();
    let token = client
        .announce(keys::alive(&run, proto::Role::Actor, "0-77").unwrap())
        .unwrap();
    let other = Session::open(&proto::bus::SessionSettings::member(&ep)).unwrap();
    let mut up = within(|| {
        let up = other.alive_now(keys::alive_all(&run), Duration::from_secs(2));
        (up.len() == 2).then_some(up)
    });
    up.sort_by_key(|(_, id)| id.clone());
    assert_eq!(
        up,
        vec![
            (proto::Role::Actor, "0-77".to_string()),
            (proto::Role::Learner, "9".to_string())
        ]
    );
    drop(token);
    within(|| {
        let up = other.alive_now(keys::alive_all(&run), Duration::from_secs(2));
        (up.len() == 1).then_some(())
    });
    other.close();
    client.close();
    router.close();
}
